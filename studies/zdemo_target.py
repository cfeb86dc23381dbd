"""Does z_demo identify terrains better when its decoder predicts the scaled change of the context?

    python studies/zdemo_target.py --scale full --data-dir D --out studies/zdemo_target

The demo VAE (`excavrl.learning.encoders.DemoVAE`) decodes every transition of another
demo of the same terrain from z_demo. Its target is the next normalised context c_t+1,
and its error is summed over the 9 channels. Most of c_t+1 is c_t (positions move little
in 0.1 s), and the one-step change of the velocity and force channels is 7-17 times that of
the height (per-channel std of c_t+1 - c_t, normalised units), so the error is mostly their
noise, which no latent can predict. A latent then earns little for its KL, and the terrains that differ in
how the bucket moves under an action stay together. The variant `scaled_delta` decodes
(c_t+1 - c_t) / s instead, s the per-channel std of that change over the training demos:
every channel counts alike. The variant `no_context` decodes the same from z_demo and a_t
alone (zeros for c_t): the context then cannot stand in for the terrain. The product offers
that decoder as `EncoderConfig.demo_decoder = "action_response"` (a decoder without the c_t
input, so its weights start from other random numbers than this variant's).

`--z-demo-dim N` sets the latent's size; `--readout mean` puts the encoder's Gaussian head
on the mean of its LSTM outputs over the demo instead of the last output (any variant), and
every cell also scores the probe on K = 10 posterior means averaged alike
(`mean_of_k_probe`) beside their product.

The variants train the demo VAE alone, with EncoderConfig's values (LSTM 128, z 5 unless
--z-demo-dim, KL 0.1 after a 500-step warm-up, Adam 1e-3, 32 context sets of K ~ U{1..10}), on the same
demos, batches and seed, and are scored by the diagnostics the encoders stage writes
(`excavrl.learning.diagnostics`): the held-out linear probe on single-demo z_demo, the
same probe on the demos' raw per-channel statistics, and the probe on products of K = 10.
The bar was set before any run (issue "evidence a reviewer accepts", item 3): the
single-demo probe at least 0.1 above the raw statistics, and products of 10 at 0.95 or more.

full: the scripted demos of every training terrain in `--data-dir`'s staging (100 each
at the paper's scale), 2000 steps. tiny: 6 synthetic demos of two synthetic terrains
(`excavrl.learning.synthetic`), 5 steps. Writes OUT/zdemo_target.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from excavrl.data.episodes import OBS_NAMES
from excavrl.data.store import staged_episodes
from excavrl.learning import EncoderConfig
from excavrl.learning.diagnostics import demo_statistics, linear_probe, product_probe
from excavrl.learning.encoders import (
    LOGVAR_MAX,
    LOGVAR_MIN,
    DemoPool,
    DemoVAE,
    PaddedEpisodes,
    demo_vae_loss,
    gaussian_kl,
    one_step_change_std,
    sample_set_latents,
)
from excavrl.learning.normalization import Normalizer
from excavrl.learning.synthetic import synthetic_episodes
from excavrl.runtime.files import write_json_atomic
from excavrl.terrains import TRAINING_TERRAINS

VARIANTS = ("next", "scaled_delta", "no_context")
SCALES = {"tiny": (("soft", "hard"), 6, 5), "full": (TRAINING_TERRAINS, None, 2000)}  # terrains, demos, steps


READOUTS = ("last", "mean")


class MeanReadoutDemoVAE(DemoVAE):
    """The demo VAE with its Gaussian head on the mean of the LSTM's outputs over the demo's
    contexts instead of the output at its last one: a summary every step counts in alike,
    as in the raw per-channel statistics the probe bar compares against."""

    def posterior(self, c: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out, _ = self.lstm(c)
        real = (torch.arange(c.shape[1])[None] <= lengths[:, None]).float().unsqueeze(-1)  # contexts 0..T
        mu, logvar = self.head((out * real).sum(1) / (lengths[:, None] + 1).float()).chunk(2, dim=-1)
        return mu, logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)


def scaled_delta_loss(vae: DemoVAE, demos: PaddedEpisodes, sets, kl_weight: float, scale: torch.Tensor,
                      generator: torch.Generator, see_context: bool = True) -> torch.Tensor:
    """demo_vae_loss with the decoder's output read as (c_t+1 - c_t) / scale; without
    `see_context` the decoder gets zeros for c_t (it predicts the change from z and a_t)."""
    z, mu, logvar = sample_set_latents(vae, demos, sets, generator)
    target = demos.select(sets.targets)
    steps = target.actions.shape[1]
    context = target.contexts[:, :-1] if see_context else torch.zeros_like(target.contexts[:, :-1])
    pred = vae.decode(z.unsqueeze(1).expand(-1, steps, -1), context, target.actions)
    want = (target.contexts[:, 1:] - target.contexts[:, :-1]) / scale
    err = (pred - want).square().sum(-1) * target.step_mask()
    return err.sum(1).mean() + kl_weight * gaussian_kl(mu, logvar).mean()


def train_and_score(variant: str, episodes: list, steps: int, seed: int = 0, kl_weight: float | None = None,
                    readout: str = "last", z_demo_dim: int | None = None) -> dict:
    # The variants are losses on the paper's decoder (it sees c_t, or zeros there), whatever the product's default.
    cfg = EncoderConfig(steps=steps, seed=seed, demo_decoder="next_context", z_demo_dim=z_demo_dim or 5,
                        **({} if kl_weight is None else {"kl_weight": kl_weight}))
    norm = Normalizer.fit(np.concatenate([ep.observations for ep in episodes]), OBS_NAMES)
    pool = DemoPool(episodes, cfg.demo_sources)
    demos = PaddedEpisodes.build(pool.episodes, norm)
    scale = one_step_change_std(demos)
    vae = (MeanReadoutDemoVAE if readout == "mean" else DemoVAE)(cfg, torch.Generator().manual_seed(seed))
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.lr)
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    t0 = time.process_time()
    for step in range(steps):
        sets = pool.sample_sets(cfg.batch_size, cfg.max_demos, rng)
        if variant == "next":
            loss, _ = demo_vae_loss(vae, demos, sets, cfg.kl_weight_at(step), gen)
        else:
            loss = scaled_delta_loss(vae, demos, sets, cfg.kl_weight_at(step), scale, gen,
                                     see_context=variant == "scaled_delta")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), cfg.grad_clip)
        opt.step()
    with torch.no_grad():
        mu, logvar = vae.posterior(demos.contexts, demos.lengths)
    labels = np.array([ep.terrain for ep in pool.episodes])
    stats = demo_statistics(pool.episodes, norm)
    single = linear_probe(mu.numpy(), labels, seed=seed)
    raw = linear_probe(stats, labels, seed=seed)
    products = product_probe(mu, logvar, labels, cfg.max_demos, seed=seed)
    # the same K demos' posterior means averaged alike (a product of equal variances): is the
    # product's precision weighting what holds it below the raw statistics' average of 10?
    means = product_probe(mu, torch.zeros_like(logvar), labels, cfg.max_demos, seed=seed)
    acc = (single or {}).get("test_accuracy")
    raw_acc = (raw or {}).get("test_accuracy")
    prod_acc = (products or {}).get("test_accuracy")
    return {"variant": variant, "seed": seed, "readout": readout, "z_demo_dim": cfg.z_demo_dim,
            "kl_weight": cfg.kl_weight, "steps": steps, "cpu_s": time.process_time() - t0,
            "single_demo_probe": acc, "raw_statistics_probe": raw_acc, "products_probe": prod_acc,
            "mean_of_k_probe": (means or {}).get("test_accuracy"),
            "products_k": cfg.max_demos, "delta_scale": [float(s) for s in scale],
            "meets_bar": None if None in (acc, raw_acc, prod_acc) else bool(acc >= raw_acc + 0.1 and prod_acc >= 0.95),
            "final_kl_per_demo": float(gaussian_kl(mu, logvar).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="tiny")
    ap.add_argument("--data-dir", help="a data folder whose staging holds the demos (full; tiny simulates its own)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    ap.add_argument("--kl-weight", type=float, help="the final KL weight (default: EncoderConfig's)")
    ap.add_argument("--seed", type=int, default=0, help="initialisation, batches, context sets and probe splits")
    ap.add_argument("--z-demo-dim", type=int, help="the size of z_demo (default: 5, the paper's)")
    ap.add_argument("--readout", choices=READOUTS, default="last",
                    help="where the demo encoder's head reads the LSTM: its last output (the product's) or "
                         "the mean of its outputs over the demo")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the result depends on it slightly)")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix("")))
    args = ap.parse_args()
    variants = args.variants.split(",")
    if bad := [v for v in variants if v not in VARIANTS]:
        ap.error(f"--variants: unknown {', '.join(bad)}; valid: {', '.join(VARIANTS)}")
    torch.set_num_threads(args.threads)
    terrains, n, steps = SCALES[args.scale]
    if args.scale == "tiny":
        episodes = synthetic_episodes(n, terrains)
    elif args.data_dir is None:
        ap.error("--scale full needs --data-dir")
    else:
        episodes = [ep for t in terrains for ep in staged_episodes(args.data_dir, t, "scripted")]
    if not episodes:
        ap.error(f"{args.data_dir}: no staged scripted demos of {', '.join(terrains)}")
    if args.seed < 0:
        ap.error(f"--seed {args.seed}: give 0 or more")
    cells = []
    for v in variants:
        cells.append(train_and_score(v, episodes, steps, seed=args.seed, kl_weight=args.kl_weight, readout=args.readout,
                                     z_demo_dim=args.z_demo_dim))
        print(cells[-1], flush=True)
    out = Path(args.out)
    name = "zdemo_target" + ("" if args.kl_weight is None else f"-kl{args.kl_weight:g}") + \
        ("" if args.readout == "last" else f"-{args.readout}-readout") + \
        ("" if args.z_demo_dim is None else f"-z{args.z_demo_dim}") + ("" if args.seed == 0 else f"-seed{args.seed}")
    name += ".json"
    write_json_atomic(out / name, {"scale": args.scale, "data_dir": str(args.data_dir),
                                                  "terrains": list(terrains), "n_demos": len(episodes),
                                                  "cells": cells})
    print(f"wrote {out / name}")


if __name__ == "__main__":
    main()
