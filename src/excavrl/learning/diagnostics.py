"""Does the encoder pair encode anything? Reconstruction, a picture of z_demo, a linear probe.

* Reconstruction: each decoder's squared error on its own target (the next normalised
  context; the demo decoder `action_response`: the scaled one-step change), mean over
  channels and steps, with the posterior mean as latent, and with the prior mean (z = 0)
  instead: the gap is what the latent contributes.
* A 2-D PCA (numpy SVD) of z_demo coloured by terrain: one dot per demo encoded alone
  (K = 1) and larger markers for products of K = 10 demos (the test-time setting).
* A linear probe: multinomial logistic regression (torch) from z_demo (K = 1) to the
  terrain, fitted on a stratified 70 % and scored on the held-out 30 %. Beside it the
  same probe on each demo's plain statistics (per-channel mean and std of its normalised
  contexts): what a hand-made summary of the demo already tells about the terrain, the
  bar z_demo should reach. And the probe on products of K = 10 demos (what the policy
  sees at test time), trained and scored on products from disjoint demos.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..data.episodes import Episode
from .encoders import ContextEncoders, DemoPool, PaddedEpisodes, product_of_gaussians


@torch.no_grad()
def reconstruction_errors(encoders: ContextEncoders, episodes: Sequence[Episode]) -> dict:
    """Both decoders' MSE on their targets, with the posterior mean and with z = 0."""
    padded = PaddedEpisodes.build(episodes, encoders.context_norm)
    mask = padded.step_mask().unsqueeze(-1)
    c, a = padded.contexts[:, :-1], padded.actions

    def mse(pred: torch.Tensor, target: torch.Tensor = padded.contexts[:, 1:]) -> float:
        return float(((pred - target).square() * mask).sum() / (mask.sum() * target.shape[-1]))

    mu_t, _, _ = encoders.traj.posterior(padded.contexts)
    mu_t = mu_t[:, :-1]
    mu_d, _ = encoders.demo.posterior(padded.contexts, padded.lengths)
    mu_d = mu_d.unsqueeze(1).expand(-1, c.shape[1], -1)
    demo_target = encoders.demo.decode_target(padded.contexts)
    return {
        "trajectory_mse": mse(encoders.traj.decode(mu_t, c, a)),
        "trajectory_mse_z0": mse(encoders.traj.decode(torch.zeros_like(mu_t), c, a)),
        "demo_mse": mse(encoders.demo.decode(mu_d, c, a), demo_target),
        "demo_mse_z0": mse(encoders.demo.decode(torch.zeros_like(mu_d), c, a), demo_target),
    }


def pca_2d(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, components (2, D), explained variance ratio (2,)) of the rows of z, by SVD."""
    z = np.asarray(z, dtype=np.float64)
    mean = z.mean(0)
    _, s, vt = np.linalg.svd(z - mean, full_matrices=False)
    var = s**2
    ratio = var / max(var.sum(), 1e-30)
    comps = np.zeros((2, z.shape[1]))
    comps[: min(2, len(vt))] = vt[:2]
    r = np.zeros(2)
    r[: min(2, len(ratio))] = ratio[:2]
    return mean, comps, r


def stratified_split(labels: np.ndarray, test_frac: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    train, test = [], []
    for c in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == c))
        n_test = int(round(test_frac * len(idx))) if len(idx) >= 2 else 0
        n_test = min(max(n_test, 1 if len(idx) >= 2 else 0), len(idx) - 1)
        test.extend(idx[:n_test])
        train.extend(idx[n_test:])
    return np.array(sorted(train)), np.array(sorted(test))


def linear_probe(z: np.ndarray, labels: np.ndarray, seed: int = 0, test_frac: float = 0.3,
                 steps: int = 500, weight_decay: float = 1e-3,
                 split: tuple[np.ndarray, np.ndarray] | None = None) -> dict | None:
    """Held-out accuracy of a multinomial logistic regression z -> label (None for < 2 classes).

    `split` (train, test row indices) replaces the stratified random split.
    """
    classes = np.unique(labels)
    if len(classes) < 2:
        return None
    y = np.searchsorted(classes, labels)
    train, test = split if split is not None else stratified_split(y, test_frac, np.random.default_rng(seed))
    if len(test) == 0:
        return None
    mean, std = z[train].mean(0), z[train].std(0) + 1e-8
    x = torch.tensor((z - mean) / std, dtype=torch.float32)
    t = torch.tensor(y)
    g = torch.Generator().manual_seed(seed)
    w = torch.nn.Parameter(0.01 * torch.randn(z.shape[1], len(classes), generator=g))
    b = torch.nn.Parameter(torch.zeros(len(classes)))
    opt = torch.optim.Adam([w, b], lr=0.05, weight_decay=weight_decay)
    tr = torch.from_numpy(train)
    for _ in range(steps):
        loss = torch.nn.functional.cross_entropy(x[tr] @ w + b, t[tr])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = (x @ w + b).argmax(1).numpy()
    counts = np.bincount(y[test], minlength=len(classes))
    return {
        "train_accuracy": float((pred[train] == y[train]).mean()),
        "test_accuracy": float((pred[test] == y[test]).mean()),
        "chance_accuracy": float(counts.max() / counts.sum()),
        "n_train": int(len(train)), "n_test": int(len(test)), "classes": [str(c) for c in classes],
    }


@torch.no_grad()
def z_demo_table(encoders: ContextEncoders, episodes: Sequence[Episode], k: int, draws: int,
                 rng: np.random.Generator, posteriors: tuple[torch.Tensor, torch.Tensor] | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """z_demo of every demo alone (K = 1) and of `draws` products of `k` demos per terrain.

    Returns (z_single (N, z), terrain of each, z_product (M, z), terrain of each).
    `posteriors`: the pool's (mu, logvar) when the caller has encoded them already.
    """
    pool = DemoPool(episodes, encoders.cfg.demo_sources)
    if not pool.episodes:
        raise ValueError(f"No demonstrations (sources {pool.sources}) among the episodes.")
    mu, logvar = posteriors if posteriors is not None else encoders.demo_posteriors(pool.episodes)
    single_t = np.array([ep.terrain for ep in pool.episodes])
    prods, prod_t = [], []
    for terrain in sorted(pool.by_terrain):
        for _ in range(draws):
            idx = torch.tensor(pool.subset(terrain, k, rng))
            m, _ = product_of_gaussians(mu[idx], logvar[idx])
            prods.append(m.numpy())
            prod_t.append(terrain)
    return mu.numpy(), single_t, np.array(prods), np.array(prod_t)


def product_probe(mu: torch.Tensor, logvar: torch.Tensor, labels: np.ndarray, k: int, draws: int = 40,
                  seed: int = 0, test_frac: float = 0.3) -> dict | None:
    """The linear probe on z_demo as the policy sees it at test time: products of `k` demos.

    mu, logvar (N, z): q_phi2 of each demo alone; labels (N,): their terrains. The demos
    are split 70/30 per terrain first; training products are drawn from the first part
    only and test products from the held-out part only (`draws` of each per terrain,
    fewer demos when a part holds fewer than k), so no demo is in both.
    """
    labels = np.asarray(labels)
    if len(np.unique(labels)) < 2:
        return None
    rng = np.random.default_rng(seed)
    train_demos, test_demos = stratified_split(np.searchsorted(np.unique(labels), labels), test_frac, rng)
    z, t, part = [], [], []
    for name, idx in (("train", train_demos), ("test", test_demos)):
        for terrain in np.unique(labels):
            own = idx[labels[idx] == terrain]
            for _ in range(draws if len(own) else 0):
                pick = torch.from_numpy(rng.choice(own, size=min(k, len(own)), replace=False))
                z.append(product_of_gaussians(mu[pick], logvar[pick])[0].numpy())
                t.append(terrain)
                part.append(name)
    part = np.array(part)
    out = linear_probe(np.array(z), np.array(t), seed=seed,
                       split=(np.flatnonzero(part == "train"), np.flatnonzero(part == "test")))
    return None if out is None else {**out, "k": k}


def plot_z_demo(z_single: np.ndarray, t_single: np.ndarray, z_prod: np.ndarray, t_prod: np.ndarray,
                path: str | Path, k: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mean, comps, ratio = pca_2d(z_single)
    p1 = (z_single - mean) @ comps.T
    p2 = (z_prod - mean) @ comps.T if len(z_prod) else np.zeros((0, 2))
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    colours = plt.get_cmap("tab10")
    for i, terrain in enumerate(sorted(set(t_single))):
        sel = t_single == terrain
        ax.scatter(p1[sel, 0], p1[sel, 1], s=10, alpha=0.5, color=colours(i % 10), label=f"{terrain} (K=1)")
        sel2 = t_prod == terrain
        if sel2.any():
            ax.scatter(p2[sel2, 0], p2[sel2, 1], s=70, marker="*", color=colours(i % 10), edgecolors="k",
                       linewidths=0.6)
    ax.set_xlabel(f"PC1 ({100 * ratio[0]:.1f} % of variance)")
    ax.set_ylabel(f"PC2 ({100 * ratio[1]:.1f} % of variance)")
    ax.set_title(f"z_demo posterior means: dots one demo, stars products of K={k}", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def demo_statistics(demos: Sequence[Episode], norm) -> np.ndarray:
    """Each demo's plain summary (N, 18): the per-channel mean and std of its normalised
    contexts, the raw-statistics probe's input (the bar z_demo should beat)."""
    return np.stack([np.concatenate([c.mean(0), c.std(0)]) for c in (norm.normalize(ep.observations) for ep in demos)])


def encoder_diagnostics(encoders: ContextEncoders, episodes: Sequence[Episode], out_dir: str | Path,
                        seed: int = 0, k: int = 10, draws: int = 5) -> dict:
    """All three diagnostics; writes z_demo_pca.png into `out_dir` and returns the numbers."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    pool = DemoPool(episodes, encoders.cfg.demo_sources)
    posteriors = encoders.demo_posteriors(pool.episodes) if pool.episodes else None  # encoded once, used twice
    z1, t1, zk, tk = z_demo_table(encoders, episodes, k, draws, rng, posteriors)
    png = plot_z_demo(z1, t1, zk, tk, out_dir / "z_demo_pca.png", k)
    stats = demo_statistics(pool.episodes, encoders.context_norm)
    return {
        "reconstruction": reconstruction_errors(encoders, episodes),
        "linear_probe": linear_probe(z1, t1, seed=seed),
        "linear_probe_context_stats": linear_probe(stats, t1, seed=seed),
        "linear_probe_products": product_probe(*posteriors, t1, k, seed=seed),
        "z_demo_pca_png": png.name,
        "n_demos": int(len(z1)),
    }
