"""Procedural textures: pure functions of surface coordinates, so a mirrored scene can reuse them exactly.

Every texture is evaluated at coordinates the renderer has already carried back through the scene's
mirror (``x -> mirror * x``), so the reflected scene shows the mirror image of the same texels.
A material is one row of :data:`MATERIAL_FIELDS`; all patterns are computed branch-free for every
ray and the material's ``pattern`` picks one, which keeps the renderer free of per-material loops.
"""

import torch
from torch import Tensor

# Column layout of a material row.
MATERIAL_FIELDS = (
    "a_r", "a_g", "a_b",  # first base colour
    "b_r", "b_g", "b_b",  # second base colour (noise / cell variation blends A -> B)
    "c_r", "c_g", "c_b",  # line colour: mortar, grout, window glass, speckles
    "pattern",  # one of PATTERNS
    "cell_u", "cell_v",  # cell size in metres (bricks, tiles, windows, stripe period)
    "line",  # line width as a fraction of the cell
    "freq",  # noise frequency in cycles per metre
    "jitter",  # weight of the per-cell random colour against the continuous noise
    "grain",  # amplitude of the fine multiplicative grain
)  # fmt: skip
PATTERNS = {"noise": 0, "bricks": 1, "windows": 2, "tiles": 3, "stripes": 4, "blotches": 5}
NUM_FIELDS = len(MATERIAL_FIELDS)


def material(a, b, c, pattern: str, cell=(1.0, 1.0), line=0.06, freq=2.0, jitter=0.5, grain=0.25) -> list:
    """One material row (a list of :data:`NUM_FIELDS` floats); colours are RGB in [0, 1]."""
    return [*a, *b, *c, float(PATTERNS[pattern]), *cell, line, freq, jitter, grain]


_PRIME_X, _PRIME_Y, _PRIME_SEED = 73856093, 19349663, 83492791


def _seed_term(seed: Tensor | int, device) -> Tensor:
    if isinstance(seed, Tensor):
        return (seed % 2**31).to(torch.int32) * _PRIME_SEED
    return torch.tensor(seed % 2**31, dtype=torch.int32, device=device) * _PRIME_SEED


def _finalize(h: Tensor) -> Tensor:
    """Avalanche an ``int32`` lattice key to [0, 1)."""
    h = h & 0x7FFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0x7FFFFFFF
    h = h ^ (h >> 16)
    return (h & 0xFFFF).to(torch.float32) * (1.0 / 65536.0)


def hash01(ix: Tensor, iy: Tensor, seed: Tensor | int = 0) -> Tensor:
    """Integer lattice hash of ``int32`` coordinates to [0, 1): wrapping integer arithmetic only, so it
    gives the same bits on every device."""
    return _finalize((ix * _PRIME_X) ^ (iy * _PRIME_Y) ^ _seed_term(seed, ix.device))


def value_noise(p: Tensor, seed: Tensor | int = 0) -> Tensor:
    """Smooth 2D value noise in [0, 1] at points ``p (..., 2)``: bilinear blend of lattice hashes."""
    cell = torch.floor(p)  # (..., 2)
    f = p - cell  # (..., 2)
    w = f * f * (3.0 - 2.0 * f)  # (..., 2) smoothstep weights
    ix, iy = cell.to(torch.int32).unbind(-1)  # (...)
    wx, wy = w.unbind(-1)  # (...)
    # the keys of the four corners share their per-axis terms (wrapping: (i + 1) P = i P + P)
    kx0 = ix * _PRIME_X
    kx1 = kx0 + _PRIME_X
    ky0 = (iy * _PRIME_Y) ^ _seed_term(seed, p.device)
    ky1 = ((iy + 1) * _PRIME_Y) ^ _seed_term(seed, p.device)
    h00, h10 = _finalize(kx0 ^ ky0), _finalize(kx1 ^ ky0)  # (...)
    h01, h11 = _finalize(kx0 ^ ky1), _finalize(kx1 ^ ky1)  # (...)
    top = h00 + wx * (h10 - h00)
    bottom = h01 + wx * (h11 - h01)
    return top + wy * (bottom - top)  # (...)


def _smoothstep(e0: float, e1: float, x: Tensor) -> Tensor:
    s = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def shade_albedo(uv: Tensor, mat: Tensor, seed: Tensor, footprint: Tensor) -> Tensor:
    """Albedo ``(N, 3)`` of surface points.

    ``uv (N, 2)``: surface coordinates in metres (``u`` along the surface, ``v`` up or across).
    ``mat (NUM_FIELDS, N)``: each point's material, one field per row (so each field is contiguous).
    ``seed (N,)`` int decorrelates primitives and faces that share a material. ``footprint (N,)``: the
    pixel's size on the surface in metres; detail finer than a pixel fades to its mean, so distant
    surfaces do not alias into flicker between frames.
    """
    a, b, c = mat[0:3], mat[3:6], mat[6:9]  # (3, N) colour-major: every op below runs on contiguous rows
    pattern = mat[9].round().to(torch.int64)  # (N,)
    cell_u, cell_v, line, freq, jitter, grain = mat[10:16]  # (N,) each
    u, v = uv[:, 0], uv[:, 1]  # (N,)
    coarse = value_noise(uv * freq[:, None], seed)  # (N,)
    fine = value_noise(uv * (4.1 * freq[:, None]) + 17.0, seed + 1)  # (N,)

    # Cells: bricks offset every other row by half a brick; the other patterns use a plain grid.
    row = torch.floor(v / cell_v)  # (N,)
    shift = torch.where(pattern == PATTERNS["bricks"], 0.5 * torch.remainder(row, 2.0), torch.zeros_like(row))
    uc = u / cell_u + shift  # (N,)
    col = torch.floor(uc)  # (N,)
    fu, fv = uc - col, v / cell_v - row  # (N,) position inside the cell, [0, 1)
    cell_rand = hash01(col.to(torch.int32), row.to(torch.int32), seed * 31 + 7)  # (N,)

    # Line mask (mortar, grout) with its width in cell fractions on both axes.
    line_v = line * cell_u / cell_v
    in_line = (fu < line) | (fv < line_v)  # (N,)
    window = (fu > 0.2) & (fu < 0.8) & (fv > 0.25) & (fv < 0.8)  # (N,)
    stripe = (fu < 0.5).to(torch.float32)  # (N,)
    blotch = _smoothstep(0.4, 0.6, coarse)  # (N,)

    # Filtering: a feature smaller than the pixel footprint fades towards its mean over the pixel,
    # so distant surfaces keep their average colour instead of aliasing into flicker between frames.
    fade = lambda size: 1.0 / (1.0 + (1.5 * footprint / size) ** 2)  # (N,) 1 = fully resolved
    keep_cell = fade(torch.minimum(cell_u, cell_v))  # (N,)
    keep_line = fade(line * torch.minimum(cell_u, cell_v))  # (N,)
    keep_noise = fade(1.0 / freq)  # (N,)
    keep_fine = fade(0.25 / freq)  # (N,)

    n1 = 0.5 + (coarse - 0.5) * keep_noise + 0.35 * (fine - 0.5) * keep_fine  # (N,)
    cell_mix = 0.5 + jitter * (cell_rand - 0.5) * keep_cell + (1 - jitter) * (n1 - 0.5)  # (N,)
    stripe_mix = 0.5 + 0.7 * (stripe - 0.5) * keep_cell + 0.3 * (n1 - 0.5)  # (N,)
    blotch_mix = 0.5 + 0.75 * (blotch - 0.5) * keep_noise + 0.25 * (fine - 0.5) * keep_fine  # (N,)
    mix = torch.stack([n1, cell_mix, n1, cell_mix, stripe_mix, blotch_mix], dim=-1).gather(
        1, pattern[:, None]
    )
    mix = (0.5 + 2.0 * (mix.squeeze(1) - 0.5)).clamp(0.0, 1.0)  # (N,) stretched: A and B at the extremes
    albedo = a + (b - a) * mix  # (3, N)

    # Mortar / grout lines and windows, blended with their area fraction once they are sub-pixel.
    line_cover = line + line_v - line * line_v  # (N,)
    line_w = in_line.float() * keep_line + (1 - keep_line) * line_cover  # (N,)
    line_w = line_w * ((pattern == PATTERNS["bricks"]) | (pattern == PATTERNS["tiles"]))  # (N,)
    win_w = (window.float() * keep_cell + (1 - keep_cell) * 0.33) * (pattern == PATTERNS["windows"])  # (N,)
    glass = c * (0.55 + 0.9 * (0.5 + (cell_rand - 0.5) * keep_cell))  # (3, N) lit and dark panes
    albedo = albedo + (c - albedo) * line_w  # (3, N)
    albedo = albedo + (glass - albedo) * win_w  # (3, N)

    grain_amp = grain * keep_fine  # (N,)
    return (albedo * (1.0 + grain_amp * (2.0 * fine - 1.0))).clamp_(0.0, 1.0).T  # (N, 3)
