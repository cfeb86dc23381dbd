"""What a `--terrain` value names (the same in every command), and the terrain specs as a table."""

from __future__ import annotations

from .catalog import TRAINING_TERRAINS, get_terrain, terrain_names


def select_terrains(terrain: str) -> list[str]:
    """The terrains a --terrain value names: ids (a comma list), 'training' or 'all'."""
    if terrain == "all":
        return list(terrain_names())
    if terrain == "training":
        return list(TRAINING_TERRAINS)
    names = [t.strip() for t in terrain.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--terrain {terrain!r} names no terrain; give ids, 'training' or 'all'.")
    for n in names:
        get_terrain(n)
    return names


def one_terrain(terrain: str) -> str:
    """A --terrain value that must name exactly one terrain."""
    if "," in terrain or terrain in ("all", "training"):
        raise ValueError(f"--terrain {terrain!r}: this command runs on one terrain; give one id "
                         "(`excavrl terrains` lists them).")
    get_terrain(terrain)
    return terrain


def terrain_table():
    """Every registered terrain's spec, one row each (`excavrl terrains`)."""
    from ..runtime.tables import text_table

    rows = []
    for name in terrain_names():
        s = get_terrain(name)
        size = ("-" if s.model == "rft" else
                f"{1e3 * s.size_range_m[0]:.0f}-{1e3 * s.size_range_m[1]:.0f}")
        real = f"{1e3 * s.physical_size_range_m[0]:.2g}-{1e3 * s.physical_size_range_m[1]:.2g}"
        dens = "-" if s.model == "rft" else f"{s.density_kg_m3:.0f}"
        fric = f"RFT zeta={s.rft_scale}" if s.model == "rft" else f"{s.friction}"
        rows.append((name, s.model, s.shape or "-", size, real, dens, fric, "yes" if s.held_out else "",
                     s.description))
    return text_table("excavrl terrains", ("id", "model", "shape", "sim size (mm)", "real size (mm)",
                                           "density kg/m^3", "friction", "held out", "description"),
                      rows, no_wrap_first=True)
