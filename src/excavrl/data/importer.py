"""`excavrl import`: logs of a real robot (CSV or NPZ) into staging and Minari datasets.

A log holds one row per agent step (10 Hz): row k has the observation c_k, the infos at
step k, and the action taken after it with the reward it earned (the transition
k -> k+1). An episode's last row has the final observation and empty action and reward
cells. One file holds one episode, or several told apart by an integer `episode`
column (each episode's rows contiguous). The columns, their units and an example are
in docs/data.md; `LOG_COLUMNS` lists them.

Everything is validated before anything is written: an error names the file, the
episode, the column and the expected form, and lists every problem of every file.
Parameters outside Table 1 are an error (`clip_params=True` clips them with a warning).
Missing rewards are recomputed with the env's formula (`recompute_rewards`).
"""

from __future__ import annotations

import csv
import hashlib
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..envs.config import PenetrationConfig
from ..primitives import PARAMETER_HIGH, PARAMETER_LOW, PARAMETER_NAMES, PARAMETER_UNITS, params_to_action
from .episodes import INFO_FIELDS, OBS_NAMES, Episode, EpisodeError
from .store import DataDirLike, DataError, as_data_dir, commit_episode, rebuild_datasets

SOURCE = "imported"
TIME_COLUMNS = ("t_s", "step")  # at least one: time in seconds, or the step index
EPISODE_COLUMN = "episode"  # optional: several episodes in one file
OBS_COLUMNS = OBS_NAMES
# The primitive parameters in their physical units. The prefix keeps the commanded pitch
# rate apart from the measured one (both are rad/s: `cmd_w_pitch_rad_s` vs `w_pitch_rad_s`).
PARAM_COLUMNS = tuple(f"cmd_{n}_{u.replace('/', '_').replace(' ', '')}"
                      for n, u in zip(PARAMETER_NAMES, PARAMETER_UNITS, strict=True))
FLAG_COLUMNS = ("jammed", "success")  # 0/1 or true/false; only an episode's last row may be 1
REQUIRED_COLUMNS = (*OBS_COLUMNS, *PARAM_COLUMNS, "depth_m", *FLAG_COLUMNS)
OPTIONAL_COLUMNS = ("reward", "max_contact_force_N")
LOG_COLUMNS = (*TIME_COLUMNS, EPISODE_COLUMN, *REQUIRED_COLUMNS, *OPTIONAL_COLUMNS)

# Unit checks: magnitudes no metre/radian/newton log of this task reaches.
POSITION_LIMIT_M = 1.0  # |x|, |z|, |depth| beyond this: millimetres
FORCE_FLOOR_N = 1.0  # the contact force never exceeds this although the teeth went...
FORCE_CHECK_DEPTH_M = 0.01  # ...this deep: kilonewtons
TIME_TOLERANCE = 0.25  # rows this far (relative) from the agent period are not 10 Hz
_TRUE = {"1", "1.0", "true", "t", "yes"}
_FALSE = {"0", "0.0", "false", "f", "no"}


class ImportValidationError(DataError, ValueError):
    """One or more logs failed validation; nothing was stored. `problems` lists each one."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{len(self.problems)} problem(s) in the logs; nothing was stored:\n{lines}")


@dataclass
class ImportResult:
    """What `import_logs` stored."""

    files: list[Path]
    episodes: list[Episode]
    staged: list[Path]  # the committed npz files
    datasets: list[str]  # the dataset ids (re)built
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- reward


def recompute_rewards(depth_m: np.ndarray, wrench: np.ndarray, jammed: np.ndarray,
                      config: PenetrationConfig | None = None) -> np.ndarray:
    """The env's per-step reward from T+1 rows of depth, wrench and jam flags (T rewards).

    Step t = 1..T reaches row t:  r_t = max(-w_1 (d_target - d_t)^2 - w_2 ||W_t||^2, -B)
    - B (H - t) [jammed_t], with B = config.step_cost_bound() and H = horizon_steps
    (the jam term is clipped at zero past the horizon): `PenetrationConfig.reward_terms`, as the env.
    """
    cfg = config or PenetrationConfig()
    depth = np.asarray(depth_m, dtype=np.float64)[1:]
    terms = cfg.reward_terms(depth, np.asarray(wrench, dtype=np.float64)[1:], np.arange(1, len(depth) + 1),
                             np.asarray(jammed, dtype=bool)[1:])
    return sum(terms.values())


# --------------------------------------------------------------------------- reading


@dataclass
class _Table:
    """A log's columns (float64, NaN where empty) and how to name its rows in messages."""

    path: Path
    columns: dict[str, np.ndarray]
    row_names: list[str]  # "line 7" (CSV) or "index 5" (NPZ), one per row
    sha256: str


def _read_csv(path: Path, problems: list[str]) -> _Table | None:
    raw = path.read_bytes()
    text = raw.decode("utf-8-sig", errors="replace").splitlines()
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text)) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        problems.append(f"{path}: the file is empty; expected a header row of column names, then one row per step.")
        return None
    (_, header), body = rows[0], rows[1:]
    header = [h.strip() for h in header]
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        problems.append(f"{path}: column(s) {', '.join(dup)} appear more than once in the header.")
        return None
    columns = {h: np.full(len(body), np.nan) for h in header}
    bad: dict[str, list[str]] = {}
    for r, (line, cells) in enumerate(body):
        if len(cells) != len(header):
            problems.append(f"{path}: line {line} has {len(cells)} cells, the header {len(header)}.")
            return None
        for h, cell in zip(header, cells, strict=True):
            columns[h][r] = _parse_cell(cell.strip(), h, line, bad)
    for h, where in bad.items():
        more = f" and {len(where) - 3} more" if len(where) > 3 else ""
        expected = "0/1 or true/false" if h in FLAG_COLUMNS else "a number (empty = missing)"
        problems.append(f"{path}: column {h!r} has unreadable cells ({'; '.join(where[:3])}{more}); "
                        f"expected {expected}.")
    if bad:
        return None
    return _Table(path, columns, [f"line {line}" for line, _ in body], hashlib.sha256(raw).hexdigest())


def _parse_cell(cell: str, column: str, line: int, bad: dict) -> float:
    if cell == "":
        return math.nan
    if column in FLAG_COLUMNS:
        low = cell.lower()
        if low in _TRUE:
            return 1.0
        if low in _FALSE:
            return 0.0
    try:
        return float(cell)
    except ValueError:
        bad.setdefault(column, []).append(f"line {line}: {cell!r}")
        return math.nan


def _read_npz(path: Path, problems: list[str]) -> _Table | None:
    raw = path.read_bytes()
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        problems.append(f"{path}: not a readable NPZ file ({exc}); expected numpy.savez output, one 1-D array "
                        "per column.")
        return None
    columns, lengths = {}, {}
    for k, a in arrays.items():
        if a.ndim != 1 or a.dtype.kind not in "biuf":
            problems.append(f"{path}: key {k!r} is a {a.dtype} array of shape {a.shape}; expected a 1-D numeric "
                            "or boolean array, one value per row.")
            continue
        columns[k] = a.astype(np.float64)
        lengths[k] = len(a)
    if len(set(lengths.values())) > 1:
        problems.append(f"{path}: the arrays have different lengths ({lengths}); every column needs one value "
                        "per row (NaN where a row has none, e.g. the last row's cmd_* and reward).")
        return None
    if len(columns) != len(arrays):
        return None
    n = next(iter(lengths.values()), 0)
    return _Table(path, columns, [f"index {i}" for i in range(n)], hashlib.sha256(raw).hexdigest())


# --------------------------------------------------------------------------- validation


def _first(mask: np.ndarray, names: list[str], values: np.ndarray | None = None) -> str:
    idx = np.flatnonzero(mask)
    where = names[idx[0]] + (f" (value {values[idx[0]]:.6g})" if values is not None else "")
    return where + (f" and {len(idx) - 1} more row(s)" if len(idx) > 1 else "")


def _unit_hint(value: float, low: float, high: float) -> str:
    for factor, hint in ((1e-3, "milli-units (mm, mm/s, mN)?"), (1e3, "kilo-units (kN)?"),
                         (math.pi / 180, "degrees?")):
        if low <= value * factor <= high:
            return f" The value would fit in {hint}"
    return ""


def _episode_problems(cols: dict[str, np.ndarray], names: list[str], where: str, cfg: PenetrationConfig,
                      clip_params: bool, notes: list[str]) -> list[str]:
    """Every problem of one episode's rows (empty when it can be imported)."""
    from ..envs.penetration import OBS_HIGH

    out = []
    n = len(names)
    if n < 2:
        return [f"{where}: {n} row(s); an episode needs at least 2 (the first observation and one step)."]
    steps = slice(0, n - 1)
    every_row = [*OBS_COLUMNS, "depth_m", *FLAG_COLUMNS] + [c for c in (*TIME_COLUMNS, "max_contact_force_N")
                                                              if c in cols]
    for c in every_row:
        bad = ~np.isfinite(cols[c])
        if bad.any():
            out.append(f"{where}: column {c!r} is empty or NaN at {_first(bad, names)}; expected a finite number "
                       "on every row.")
    for c in [*PARAM_COLUMNS] + (["reward"] if "reward" in cols else []):
        bad = ~np.isfinite(cols[c][steps])
        if bad.any():
            out.append(f"{where}: column {c!r} is empty or NaN at {_first(bad, names[:-1])}; expected a finite "
                       "number on every row but the episode's last.")
        if np.isfinite(cols[c][-1]):
            out.append(f"{where}: column {c!r} has a value on the episode's last row ({names[-1]}); that row holds "
                       "the final observation: leave its cmd_* and reward cells empty (NaN in NPZ).")
    if out:
        return out
    # Time: 10 Hz rows in order.
    if "step" in cols:
        d = np.diff(cols["step"])
        if np.any(d != 1):
            out.append(f"{where}: column 'step' does not count up by 1 at {_first(np.r_[d != 1, False], names)}; "
                       "expected consecutive integers, one row per agent step.")
    if "t_s" in cols:
        period = 1.0 / cfg.agent_rate_hz
        d = np.diff(cols["t_s"])
        bad = np.abs(d - period) > TIME_TOLERANCE * period
        if bad.any():
            out.append(f"{where}: column 't_s' steps by {d[np.argmax(bad)]:.4g} s at "
                       f"{_first(np.r_[bad, False], names)}; expected {period:g} s per row (the "
                       f"{cfg.agent_rate_hz:g} Hz agent rate, +-{TIME_TOLERANCE:.0%}): resample the log.")
    # Units of the observation channels.
    for c, hint in (("x_m", "millimetres"), ("z_m", "millimetres"), ("depth_m", "millimetres")):
        big = np.abs(cols[c]) > POSITION_LIMIT_M
        if big.any():
            out.append(f"{where}: column {c!r} reaches |{c}| = {np.abs(cols[c]).max():.4g} > {POSITION_LIMIT_M} m "
                       f"at {_first(big, names)}; this looks like {hint}: expected metres.")
    big = np.abs(cols["pitch_rad"]) > math.pi
    if big.any():
        out.append(f"{where}: column 'pitch_rad' reaches {np.abs(cols['pitch_rad']).max():.4g} > pi at "
                   f"{_first(big, names)}; this looks like degrees: expected radians.")
    peak = float(np.hypot(cols["F_x_N"], cols["F_z_N"]).max())
    if peak < FORCE_FLOOR_N and cols["depth_m"].max() > FORCE_CHECK_DEPTH_M:
        out.append(f"{where}: columns 'F_x_N', 'F_z_N' never exceed {peak:.3g} N although depth_m reaches "
                   f"{cols['depth_m'].max():.3g} m; this looks like kilonewtons: expected newtons.")
    if "max_contact_force_N" in cols:
        m = cols["max_contact_force_N"]
        if m.min() < 0:
            out.append(f"{where}: column 'max_contact_force_N' is negative at {_first(m < 0, names, m)}; "
                       "expected a force magnitude >= 0 N.")
        elif m.max() < FORCE_FLOOR_N and cols["depth_m"].max() > FORCE_CHECK_DEPTH_M:
            out.append(f"{where}: column 'max_contact_force_N' never exceeds {m.max():.3g} N although depth_m "
                       f"reaches {cols['depth_m'].max():.3g} m; this looks like kilonewtons: expected newtons.")
    if not out:
        for c, bound in zip(OBS_COLUMNS, OBS_HIGH, strict=True):
            big = np.abs(cols[c]) > bound
            if big.any():
                hint = _unit_hint(float(cols[c][big][0]), -float(bound), float(bound))
                out.append(f"{where}: column {c!r} is outside the observation bound +-{float(bound):g} at "
                           f"{_first(big, names, cols[c])}; check its unit.{hint}")
    # Flags.
    for c in FLAG_COLUMNS:
        v = cols[c]
        if not np.all((v == 0) | (v == 1)):
            out.append(f"{where}: column {c!r} holds {v[(v != 0) & (v != 1)][0]:.4g} at "
                       f"{_first((v != 0) & (v != 1), names)}; expected 0/1 or true/false.")
        elif v[:-1].any():
            out.append(f"{where}: column {c!r} is 1 at {_first(np.r_[v[:-1] == 1, False], names)} before the "
                       "episode's last row; an episode ends at its first jam or success: split the log there.")
    if cols["jammed"][-1] == 1 and cols["success"][-1] == 1:
        out.append(f"{where}: columns 'jammed' and 'success' are both 1 on the last row ({names[-1]}); a jammed "
                   "episode is not a success.")
    # Table 1 ranges of the parameters.
    for c, low, high, unit in zip(PARAM_COLUMNS, PARAMETER_LOW, PARAMETER_HIGH, PARAMETER_UNITS, strict=True):
        v = cols[c][steps]
        tol = 1e-9 * (high - low)
        bad = (v < low - tol) | (v > high + tol)
        if not bad.any():
            continue
        text = (f"{where}: column {c!r} is outside Table 1's [{low:g}, {high:g}] {unit} at "
                f"{_first(bad, names[:-1], v)}")
        if clip_params:
            notes.append(text + "; clipped to the range.")
        else:
            out.append(text + f".{_unit_hint(float(v[bad][0]), low, high)} Fix the log, or pass clip_params=True "
                       "(`--clip-params`) to clip to the range.")
    return out


def _sanitize(stem: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_-]+", "_", stem).strip("_") or "log"
    return s[:40]


def read_log(path: str | Path, terrain: str, *, clip_params: bool = False,
             config: PenetrationConfig | None = None) -> tuple[list[Episode], list[str]]:
    """Validate one CSV or NPZ log: (its episodes, warnings); ImportValidationError listing every problem."""
    path = Path(path)
    cfg = config or PenetrationConfig(terrain=terrain)
    problems: list[str] = []
    notes: list[str] = []
    if not path.is_file():
        raise ImportValidationError([f"{path}: no such file."])
    suffix = path.suffix.lower()
    if suffix == ".csv":
        table = _read_csv(path, problems)
    elif suffix == ".npz":
        table = _read_npz(path, problems)
    else:
        raise ImportValidationError([f"{path}: unknown log format {suffix!r}; expected a .csv or .npz file "
                                     "(docs/data.md, 'Importing robot logs')."])
    if table is None:
        raise ImportValidationError(problems)
    cols = table.columns
    missing = [c for c in REQUIRED_COLUMNS if c not in cols]
    if not any(c in cols for c in TIME_COLUMNS):
        missing.insert(0, " or ".join(TIME_COLUMNS))
    if missing:
        raise ImportValidationError([f"{path}: missing column(s) {', '.join(missing)}; expected the columns "
                                     f"{', '.join(LOG_COLUMNS)} (optional: {', '.join(OPTIONAL_COLUMNS)}, "
                                     f"{EPISODE_COLUMN}, and one of {', '.join(TIME_COLUMNS)})."])
    unknown = [c for c in cols if c not in LOG_COLUMNS]
    if unknown:
        notes.append(f"{path}: ignored unknown column(s) {', '.join(unknown)} (known: {', '.join(LOG_COLUMNS)}).")
    groups = _episode_rows(table, problems)
    episodes = []
    sha = table.sha256
    for eid, rows in groups:
        where = f"{path}" + (f" episode {eid}" if eid is not None else "")
        ep_cols = {c: v[rows] for c, v in cols.items() if c in LOG_COLUMNS}
        names = [table.row_names[i] for i in rows]
        before = len(notes)
        found = _episode_problems(ep_cols, names, where, cfg, clip_params, notes)
        if found:
            problems.extend(found)
            continue
        key = f"{_sanitize(path.stem)}-{sha[:8]}" + (f"-{eid}" if eid is not None else "")
        meta = {"log_key": key, "log_file": path.name, "log_sha256": sha, "log_episode": eid,
                "reward_recomputed": "reward" not in ep_cols, "params_clipped": len(notes) > before}
        try:
            episodes.append(_episode(ep_cols, terrain, cfg, meta))
        except EpisodeError as exc:
            problems.append(f"{where}: {exc}")
    if problems:
        raise ImportValidationError(problems)
    return episodes, notes


def _episode_rows(table: _Table, problems: list[str]) -> list[tuple[int | None, np.ndarray]]:
    n = len(table.row_names)
    if EPISODE_COLUMN not in table.columns:
        return [(None, np.arange(n))]
    e = table.columns[EPISODE_COLUMN]
    bad = ~np.isfinite(e) | (e != np.round(e))
    if bad.any():
        problems.append(f"{table.path}: column 'episode' is not an integer at {_first(bad, table.row_names)}; "
                        "expected an integer episode id on every row.")
        return []
    out = []
    starts = np.flatnonzero(np.r_[True, e[1:] != e[:-1]])
    ids = e[starts].astype(int)
    if len(set(ids.tolist())) != len(ids):
        again = next(i for i in ids.tolist() if ids.tolist().count(i) > 1)
        problems.append(f"{table.path}: the rows of episode {again} are not contiguous; expected each episode's "
                        "rows together, in step order.")
        return []
    for s, stop, eid in zip(starts, [*starts[1:], n], ids, strict=True):
        out.append((int(eid), np.arange(s, stop)))
    return out


def _episode(cols: dict[str, np.ndarray], terrain: str, cfg: PenetrationConfig, meta: dict) -> Episode:
    obs64 = np.stack([cols[c] for c in OBS_COLUMNS], axis=1)
    params = np.stack([cols[c][:-1] for c in PARAM_COLUMNS], axis=1)
    params = np.clip(params, PARAMETER_LOW, PARAMETER_HIGH)
    actions = np.clip(params_to_action(params), -1.0, 1.0).astype(np.float32)
    wrench = obs64[:, 6:9].copy()
    if "max_contact_force_N" in cols:
        max_force = cols["max_contact_force_N"].astype(np.float64)
    else:  # a lower bound of the env's 1 kHz maximum: the running maximum of the 10 Hz samples
        max_force = np.maximum.accumulate(np.hypot(wrench[:, 0], wrench[:, 1]))
    infos = {"depth_m": cols["depth_m"].astype(np.float64), "wrench": wrench, "max_contact_force_N": max_force,
             "jammed": cols["jammed"] == 1, "success": cols["success"] == 1}
    assert set(infos) == set(INFO_FIELDS)
    rewards = (cols["reward"][:-1].astype(np.float64) if "reward" in cols
               else recompute_rewards(infos["depth_m"], wrench, infos["jammed"], cfg))
    t = len(rewards)
    terminal = bool(infos["jammed"][-1] or infos["success"][-1])
    terminations = np.zeros(t, bool)
    truncations = np.zeros(t, bool)
    terminations[-1] = terminal
    truncations[-1] = not terminal
    return Episode(observations=obs64.astype(np.float32), actions=actions, rewards=rewards,
                   terminations=terminations, truncations=truncations, infos=infos, terrain=terrain,
                   source=SOURCE, seed=-1, meta=meta)


# --------------------------------------------------------------------------- import


def import_logs(paths: Iterable[str | Path], terrain: str, data_dir: DataDirLike | None = None, *,
                clip_params: bool = False, build: bool = True) -> ImportResult:
    """Validate every log, then stage their episodes as source 'imported' and rebuild the datasets.

    Warnings (clipped parameters, ignored columns, duplicate files) are returned in the
    result, not printed. Nothing is written unless every file passes (ImportValidationError lists each problem).
    Re-importing a file replaces its own episodes (their keys hash the file's content).
    With `build`, `excavrl/<terrain>/imported-v0` and the combined datasets are updated.
    """
    from ..terrains import get_terrain

    dd = as_data_dir(data_dir)
    dd.check_writable()
    try:
        get_terrain(terrain)
    except ValueError as exc:
        raise ImportValidationError([str(exc)]) from None
    paths = [Path(p) for p in paths]
    if not paths:
        raise ImportValidationError(["no log files given; expected one or more .csv or .npz files."])
    cfg = PenetrationConfig(terrain=terrain)
    problems, notes, episodes, seen = [], [], [], {}
    for path in paths:
        try:
            eps, w = read_log(path, terrain, clip_params=clip_params, config=cfg)
        except ImportValidationError as exc:
            problems.extend(exc.problems)
            continue
        sha = eps[0].meta["log_sha256"] if eps else None
        if sha in seen:
            notes.append(f"{path}: the same content as {seen[sha]}; imported once.")
            continue
        seen[sha] = path
        episodes.extend(eps)
        notes.extend(w)
    if problems:
        raise ImportValidationError(problems)
    staged = [commit_episode(ep, dd) for ep in episodes]
    datasets = rebuild_datasets(dd, terrain, SOURCE) if build else []
    return ImportResult(files=paths, episodes=episodes, staged=staged, datasets=datasets, warnings=notes)


# --------------------------------------------------------------------------- export


def episode_columns(ep: Episode) -> dict[str, np.ndarray]:
    """An episode as log columns (the inverse of the import; for examples, tests and exports)."""
    from ..primitives import action_to_params

    t = ep.length
    cols: dict[str, np.ndarray] = {"step": np.arange(t + 1, dtype=np.float64)}
    for i, c in enumerate(OBS_COLUMNS):
        cols[c] = ep.observations[:, i].astype(np.float64)
    params = np.array([action_to_params(a) for a in ep.actions])
    for i, c in enumerate(PARAM_COLUMNS):
        cols[c] = np.r_[params[:, i], np.nan]
    cols["reward"] = np.r_[ep.rewards, np.nan]
    cols["depth_m"] = np.asarray(ep.infos["depth_m"], dtype=np.float64)
    cols["max_contact_force_N"] = np.asarray(ep.infos["max_contact_force_N"], dtype=np.float64)
    cols["jammed"] = np.asarray(ep.infos["jammed"], dtype=np.float64)
    cols["success"] = np.asarray(ep.infos["success"], dtype=np.float64)
    return cols


def write_csv(path: str | Path, columns: dict[str, np.ndarray], episode: np.ndarray | None = None) -> Path:
    """Write log columns as a CSV (empty cells for NaN); `episode` adds the episode column."""
    path = Path(path)
    cols = dict(columns) if episode is None else {EPISODE_COLUMN: np.asarray(episode), **columns}
    names = list(cols)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for r in range(len(cols[names[0]])):
            w.writerow([_cell(c, cols[c][r]) for c in names])
    return path


def _cell(column: str, value) -> str:
    if not np.isfinite(value):
        return ""
    if column in (EPISODE_COLUMN, "step", *FLAG_COLUMNS):
        return str(int(value))
    return repr(float(value))  # shortest text that reads back to the same float64
