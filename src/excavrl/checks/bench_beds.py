"""`excavrl bench beds`: what a settled bed costs and whether it stays at rest.

Per particle terrain, one strip is settled from scratch (no cache) and measured:
- the CPU time it took, per bed (the strip holds `strip_beds` beds);
- particles per bed, the fill height and how level the surface came out;
- a still-bed test: the settled strip stepped for `still_seconds` at the episode
  physics (its rotational inertia scaling included) with nothing touching it (no
  damping, no speed cap), then the particles'
  speeds (quantiles of each particle's largest linear and angular speed) and how far
  they crept from where the bed was stored. A bed that creeps or rattles here gives
  episodes a moving terrain and a noisy wrench before the bucket does anything.
Scene fields can be overridden (`overrides`), so a solver or contact setting is measured
by the same command that measures the defaults.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..runtime.parallel import run_tasks
from ..runtime.provenance import hardware, versions, write_json_atomic


def scene_config(overrides: dict | None = None):
    """The default SceneConfig with `overrides` (field -> value), each field checked."""
    from ..scene.config import SceneConfig

    base = SceneConfig()
    names = {f.name for f in dataclasses.fields(SceneConfig)}
    bad = sorted(set(overrides or {}) - names)
    if bad:
        raise ValueError(f"Unknown scene field(s) {', '.join(bad)}; valid: {', '.join(sorted(names - {'bucket'}))}.")
    return dataclasses.replace(base, **(overrides or {}))


def parse_overrides(items: list[str] | None) -> dict:
    """`FIELD=VALUE` strings -> {field: value}, the value read as JSON (true, 0.002, 25)."""
    import json

    out = {}
    for item in items or []:
        field, sep, value = item.partition("=")
        if not sep or not field:
            raise ValueError(f"--scene {item!r}: expected FIELD=VALUE, e.g. timestep_s=0.002.")
        try:
            out[field] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--scene {item!r}: the value {value!r} is not a number, true or false.") from None
    return out


def _still_bed(spec, cfg, strip, seconds: float) -> dict:
    import mujoco

    from ..scene.bucket import ImpedanceGains
    from ..scene.builder import build_scene

    model = build_scene(cfg, ImpedanceGains(), spec, strip.shapes, strip.pos, strip.quat, strip.slab_width_m,
                        with_bucket=False, tray_length_m=strip.length_m)
    # The episode's rotational inertia scaling (builder.scale_rotational_inertia) on every particle.
    for j in range(model.njnt):
        adr, body = model.jnt_dofadr[j], model.jnt_bodyid[j]
        model.dof_armature[adr:adr + 6] = (spec.rotational_inertia_scale - 1.0) * model.body_inertia[body].max()
    data = mujoco.MjData(model)
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
    v = np.abs(data.qvel).reshape(-1, 6)
    drift = np.linalg.norm(data.qpos.reshape(-1, 7)[:, :3] - strip.pos, axis=1)
    return {
        "still_seconds": seconds,
        "linear_speed_m_s_q50_99_max": [float(q) for q in np.quantile(v[:, :3].max(axis=1), [0.5, 0.99, 1.0])],
        "angular_speed_rad_s_q50_99_max": [float(q) for q in np.quantile(v[:, 3:].max(axis=1), [0.5, 0.99, 1.0])],
        "drift_m_q50_99_max": [float(q) for q in np.quantile(drift, [0.5, 0.99, 1.0])],
        "mujoco_warnings": int(sum(w.number for w in data.warning)),
    }


def _bench_one(task: tuple) -> dict:
    from ..scene.beds import settle_strip
    from ..terrains import get_terrain

    terrain, overrides, still_seconds = task
    spec, cfg = get_terrain(terrain), scene_config(overrides)
    strip = settle_strip(spec, cfg, 0)
    beds = [strip.bed(w, cfg) for w in range(cfg.strip_beds)]
    return {
        "terrain": terrain,
        "settle_cpu_s_per_bed": strip.settle_cpu_s / cfg.strip_beds,
        "strip_beds": cfg.strip_beds,
        "particles_per_bed": float(np.mean([len(b.pos) for b in beds])),
        "fill_height_m": strip.fill_height_m,
        "surface_std_m": float(np.std(strip.surface_z_m)),
        **_still_bed(spec, cfg, strip, still_seconds),
    }


def bench_beds(terrains: list[str], json_path: str | None, overrides: dict | None = None,
               still_seconds: float = 0.5) -> dict:
    """Settle one strip per particle terrain in a fresh process and measure it."""
    from ..terrains import get_terrain

    scene_config(overrides)  # an unknown field fails here, before any settling
    particle = [t for t in terrains if get_terrain(t).model == "particles"]
    if not particle:
        raise ValueError(f"No particle terrain among {', '.join(terrains)}: a continuum has no beds to settle.")
    # One fresh process per terrain, one at a time: each settles alone, as a user's first episode does.
    rows = run_tasks(_bench_one, [(t, overrides or {}, still_seconds) for t in particle], 1, "bench beds",
                     start_method="spawn", fresh_process=True)
    report = {"terrains": {r["terrain"]: r for r in rows}, "scene_overrides": overrides or {},
              "scene": scene_config(overrides).to_dict(), "versions": versions(), "hardware": hardware()}
    if json_path:
        write_json_atomic(json_path, report)
    return report
