"""How much of its terrain does one demonstration say? Supervised ceilings beside z_demo's bar.

    python studies/demo_information.py --scale full --data-dir D --out studies/demo_information

The z_demo bar (issue "evidence a reviewer accepts", item 3) asks the linear probe on one
demo's z_demo to beat the same probe on the demo's raw per-channel statistics by 0.1, and
products of K = 10 demos to reach 0.95. An encoder of one demo can only pass on what that
demo holds. This study measures what it holds, with the labels themselves as the teacher,
on the same demos, the same normalisation and the same 70/30 stratified splits as the
encoders' diagnostics:

* `linear_raw`: the diagnostics' linear probe on the 18 raw statistics (the bar's reference);
* `mlp_raw`: a one-hidden-layer classifier (64 units) on the same 18 numbers;
* `lstm_supervised`: an LSTM classifier (128 units, the demo encoder's size) on the whole
  demo, contexts and actions, read out from the mean and the last of its outputs and
  trained on the terrain label by cross-entropy: the best an encoder of this form does
  when it is told the answer;
* `raw_mean_of_k`: the product probe on the raw statistics as unit-variance Gaussians,
  i.e. the statistics averaged over K = 1, 3, 10 demos.

Reading, fixed before the full run: if `lstm_supervised` and `mlp_raw` stay below
`linear_raw` + 0.1, the single-demo part of the bar asks for more than one demonstration
carries on these terrains, and no change of the unsupervised objective can be expected to
meet it; the products part is within reach if `raw_mean_of_k` at K = 10 reaches 0.95.

full: the scripted demos of every training terrain in `--data-dir`'s staging, 3 splits,
2000 LSTM steps. tiny: synthetic demos of two synthetic terrains, 1 split, 5 steps.
Writes OUT/demo_information.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from excavrl.data.episodes import OBS_NAMES
from excavrl.data.store import staged_episodes
from excavrl.learning.diagnostics import demo_statistics, linear_probe, product_probe, stratified_split
from excavrl.learning.normalization import Normalizer
from excavrl.learning.synthetic import synthetic_episodes
from excavrl.runtime.files import write_json_atomic
from excavrl.terrains import TRAINING_TERRAINS

# scale -> (terrains, demos per terrain, splits, LSTM steps)
SCALES = {"tiny": (("soft", "hard"), 6, 1, 5), "full": (TRAINING_TERRAINS, None, 3, 2000)}
KS = (1, 3, 10)


def padded(episodes, norm) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, T, 9 + 8) normalised contexts beside the actions taken from them, zero-padded; lengths (N,)."""
    lengths = np.array([len(ep.actions) for ep in episodes])
    x = np.zeros((len(episodes), lengths.max(), len(OBS_NAMES) + episodes[0].actions.shape[1]), np.float32)
    for i, ep in enumerate(episodes):
        n = lengths[i]
        x[i, :n, :len(OBS_NAMES)] = norm.normalize(ep.observations)[:n]
        x[i, :n, len(OBS_NAMES):] = ep.actions
    return torch.from_numpy(x), torch.from_numpy(lengths)


class SequenceClassifier(torch.nn.Module):
    """LSTM over a demo; logits from the mean and the last of its outputs over the real steps."""

    def __init__(self, inputs: int, classes: int, hidden: int = 128):
        super().__init__()
        self.lstm = torch.nn.LSTM(inputs, hidden, batch_first=True)
        self.head = torch.nn.Linear(2 * hidden, classes)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        mask = (torch.arange(x.shape[1])[None] < lengths[:, None]).float().unsqueeze(-1)
        mean = (out * mask).sum(1) / lengths[:, None].float()
        last = out[torch.arange(len(x)), lengths - 1]
        return self.head(torch.cat([mean, last], -1))


def fit(model: torch.nn.Module, inputs, y: torch.Tensor, train: np.ndarray, steps: int, lr: float,
        batch: int, rng: np.random.Generator) -> None:
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=1e-4)
    for _ in range(steps):
        b = torch.from_numpy(rng.choice(train, size=min(batch, len(train)), replace=False))
        loss = torch.nn.functional.cross_entropy(model(*(t[b] for t in inputs)), y[b])
        opt.zero_grad()
        loss.backward()
        opt.step()


@torch.no_grad()
def accuracy(model, inputs, y: torch.Tensor, rows: np.ndarray) -> float:
    r = torch.from_numpy(rows)
    return float((model(*(t[r] for t in inputs)).argmax(1) == y[r]).float().mean())


def confusion(model, inputs, y: torch.Tensor, rows: np.ndarray, classes: int) -> list[list[int]]:
    with torch.no_grad():
        pred = model(*(t[torch.from_numpy(rows)] for t in inputs)).argmax(1).numpy()
    m = np.zeros((classes, classes), int)
    np.add.at(m, (y.numpy()[rows], pred), 1)
    return m.tolist()  # rows: the true terrain, columns: the predicted one


def one_split(split: int, episodes, classes: list[str], steps: int) -> dict:
    labels = np.array([ep.terrain for ep in episodes])
    y = torch.from_numpy(np.searchsorted(classes, labels))
    train, test = stratified_split(y.numpy(), 0.3, np.random.default_rng(split))  # the diagnostics' split
    norm = Normalizer.fit(np.concatenate([ep.observations for ep in episodes]), OBS_NAMES)
    stats = demo_statistics(episodes, norm)
    torch.manual_seed(split)
    rng = np.random.default_rng(split)
    t0 = time.process_time()
    mean, std = stats[train].mean(0), stats[train].std(0) + 1e-8
    raw = (torch.tensor((stats - mean) / std, dtype=torch.float32),)
    mlp = torch.nn.Sequential(torch.nn.Linear(stats.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, len(classes)))
    fit(mlp, raw, y, train, steps=max(steps // 4, 1), lr=1e-2, batch=len(train), rng=rng)
    seq = padded(episodes, norm)
    lstm = SequenceClassifier(seq[0].shape[-1], len(classes))
    fit(lstm, seq, y, train, steps=steps, lr=3e-3, batch=64, rng=rng)
    stats_t = torch.tensor(stats, dtype=torch.float32)
    return {
        "split": split,
        "linear_raw": linear_probe(stats, labels, seed=split)["test_accuracy"],
        "mlp_raw": accuracy(mlp, raw, y, test), "mlp_raw_train": accuracy(mlp, raw, y, train),
        "lstm_supervised": accuracy(lstm, seq, y, test), "lstm_supervised_train": accuracy(lstm, seq, y, train),
        "lstm_confusion": confusion(lstm, seq, y, test, len(classes)),
        "raw_mean_of_k": {k: product_probe(stats_t, torch.zeros_like(stats_t), labels, k, seed=split)["test_accuracy"]
                          for k in KS},
        "cpu_s": time.process_time() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="tiny")
    ap.add_argument("--data-dir", help="a data folder whose staging holds the demos (full; tiny makes its own)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix("")))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    terrains, n, splits, steps = SCALES[args.scale]
    if args.scale == "tiny":
        episodes = synthetic_episodes(n, terrains)
    elif args.data_dir is None:
        ap.error("--scale full needs --data-dir")
    else:
        episodes = [ep for t in terrains for ep in staged_episodes(args.data_dir, t, "scripted")]
    classes = sorted({ep.terrain for ep in episodes})
    if len(classes) < 2:
        ap.error(f"{args.data_dir}: scripted demos of at least two terrains are needed, found {classes or 'none'}")
    cells = []
    for split in range(splits):
        cells.append(one_split(split, episodes, classes, steps))
        print({k: v for k, v in cells[-1].items() if k != "lstm_confusion"}, flush=True)
    summary = {key: float(np.mean([c[key] for c in cells])) for key in ("linear_raw", "mlp_raw", "lstm_supervised")}
    summary["raw_mean_of_k"] = {k: float(np.mean([c["raw_mean_of_k"][k] for c in cells])) for k in KS}
    out = Path(args.out)
    write_json_atomic(out / "demo_information.json",
                      {"scale": args.scale, "data_dir": str(args.data_dir), "terrains": classes,
                       "n_demos": len(episodes), "steps": steps, "summary": summary, "cells": cells})
    print(summary)
    print(f"wrote {out / 'demo_information.json'}")


if __name__ == "__main__":
    main()
