"""Scene layouts: a furnished room, a long corridor and a larger office, jittered per seed.

Temperatures are plausible indoor values (degC): walls ~21, floor a little cooler, ceiling a little
warmer (warm air rises), windows cold, radiators / pipes / monitors / people warm. Objects stand
near the walls so the camera path through the middle keeps >= 0.5 m clearance.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from tomgs_recon.errors import InputError
from tomgs_recon.simulate.scene import SCENES, Box, Cylinder, Material, Scene

# Shared material library. Index by name through _MatLib.
_WALL = Material("wall", 21.0, noise_amp=0.35, noise_freq=1.2, grad=0.25, band_height=0.09, band_dk=-1.2)
_FLOOR = Material("floor", 19.5, noise_amp=0.3, noise_freq=1.8, lines=(0.5, 0.5, 0.0), line_width=0.015, line_dk=-0.35)
_CEIL = Material("ceiling", 22.5, noise_amp=0.25, noise_freq=1.0, lines=(0.6, 0.6, 0.0), line_width=0.025, line_dk=-0.4)


class _MatLib:
    def __init__(self, rng: np.random.Generator):
        self.mats: list[Material] = []
        self.rng = rng

    def add(self, m: Material, jitter: float = 0.0) -> int:
        if jitter:
            m = replace(m, temp_c=m.temp_c + float(self.rng.uniform(-jitter, jitter)))
        self.mats.append(m)
        return len(self.mats) - 1


def build_scene(name: str, seed: int = 0, path_length: float = 4.0) -> Scene:
    """Scene ``name`` (one of ``SCENES``) jittered by ``seed``. ``path_length`` (m) lets the
    corridor grow with the camera path so the camera never reaches its end wall."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 11]))
    if name == "room":
        return _room(rng, seed, size=(7.0, 6.0, 3.0), n_extra=0)
    if name == "office":
        return _room(rng, seed, size=(9.0, 7.5, 3.2), n_extra=4)
    if name == "corridor":
        return _corridor(rng, seed, path_length)
    raise InputError(f"unknown scene {name!r} (choose from {', '.join(SCENES)})")


def _u(rng, a, b):
    return float(rng.uniform(a, b))


def _room(rng: np.random.Generator, seed: int, size, n_extra: int) -> Scene:
    lib = _MatLib(rng)
    W = size[0] + _u(rng, -0.4, 0.4)
    D = size[1] + _u(rng, -0.4, 0.4)
    H = size[2] + _u(rng, -0.1, 0.2)
    wall = lib.add(_WALL, 0.5)
    wall2 = lib.add(Material("wall_b", 21.5, noise_amp=0.4, noise_freq=0.9, grad=0.3, band_height=0.09,
                             band_dk=-1.0), 0.5)
    floor = lib.add(_FLOOR, 0.5)
    ceil = lib.add(_CEIL, 0.5)
    boxes: list[Box] = []
    cyls: list[Cylinder] = []
    blobs_c, blobs_s, blobs_a = [], [], []
    # --- north wall (y = D): window with frame, radiator below it ------------------------
    wx = _u(rng, 0.35, 0.65) * W
    window = lib.add(Material("window", 12.0, noise_amp=0.6, noise_freq=0.8, grad=0.8, lines=(0.7, 0.0, 0.0),
                              line_width=0.06, line_dk=6.0), 1.5)
    boxes.append(Box((wx, D - 0.03, 1.55), (0.8, 0.04, 0.55), 0.0, window))
    rad = lib.add(Material("radiator", 42.0, noise_amp=0.8, noise_freq=2.0, lines=(0.06, 0.0, 0.0),
                           line_width=0.02, line_dk=-5.0), 4.0)
    boxes.append(Box((wx, D - 0.08, 0.55), (0.6, 0.05, 0.3), 0.0, rad))
    blobs_c.append((wx, D, 1.0)); blobs_s.append(0.45); blobs_a.append(2.5)
    # --- east wall (x = W): door with panels, cabinet ------------------------------------
    dy = _u(rng, 0.2, 0.4) * D
    door = lib.add(Material("door", 20.0, noise_amp=0.3, noise_freq=2.0, lines=(0.0, 0.45, 0.7),
                            line_width=0.03, line_dk=0.8), 0.8)
    boxes.append(Box((W - 0.02, dy, 1.02), (0.03, 0.46, 1.02), 0.0, door))
    cab = lib.add(Material("cabinet", 22.0, noise_amp=0.5, noise_freq=2.5, lines=(0.0, 0.5, 0.45),
                           line_width=0.015, line_dk=-0.8), 1.0)
    boxes.append(Box((W - 0.3, _u(rng, 0.62, 0.8) * D, 0.9), (0.28, 0.5, 0.9), 0.0, cab))
    # --- south wall (y = 0): desk, monitor, PC, mug --------------------------------------
    tx = _u(rng, 0.3, 0.6) * W
    desk = lib.add(Material("desk", 21.0, noise_amp=0.5, noise_freq=3.0), 0.7)
    boxes.append(Box((tx, 0.45, 0.74), (0.8, 0.4, 0.025), _u(rng, -0.04, 0.04), desk))
    legm = lib.add(Material("leg", 20.0, noise_amp=0.2, noise_freq=4.0), 0.5)
    for sx in (-0.72, 0.72):
        for sy in (0.12, 0.78):
            cyls.append(Cylinder((tx + sx, sy, 0.36), 2, 0.025, 0.36, legm))
    mon = lib.add(Material("monitor", 32.0, noise_amp=1.0, noise_freq=2.5, grad=3.0), 2.0)
    boxes.append(Box((tx - 0.2, 0.3, 1.05), (0.3, 0.03, 0.2), 0.0, mon))
    blobs_c.append((tx - 0.2, 0.05, 1.45)); blobs_s.append(0.35); blobs_a.append(1.5)
    pc = lib.add(Material("pc", 27.0, noise_amp=0.8, noise_freq=3.0, lines=(0.0, 0.0, 0.08), line_width=0.01,
                          line_dk=1.5), 1.5)
    boxes.append(Box((tx + 0.5, 0.4, 0.25), (0.1, 0.25, 0.23), 0.0, pc))
    mug = lib.add(Material("mug", 48.0, noise_amp=1.0, noise_freq=6.0, grad=-6.0), 5.0)
    cyls.append(Cylinder((tx + 0.3, 0.35, 0.815), 2, 0.045, 0.05, mug))
    # --- west wall (x = 0): shelf, person, bin, heating pipe -----------------------------
    shelf = lib.add(Material("shelf", 20.5, noise_amp=0.9, noise_freq=3.5, lines=(0.0, 0.0, 0.36),
                             line_width=0.03, line_dk=1.2), 0.6)
    boxes.append(Box((0.2, _u(rng, 0.55, 0.7) * D, 0.95), (0.18, 0.6, 0.95), 0.0, shelf))
    person = lib.add(Material("person", 31.0, noise_amp=1.2, noise_freq=2.0, grad=1.0), 1.5)
    cyls.append(Cylinder((_u(rng, 0.7, 1.0), _u(rng, 0.18, 0.3) * D, 0.85), 2, 0.19, 0.85, person))
    head = lib.add(Material("head", 34.0, noise_amp=0.8, noise_freq=5.0), 0.8)
    boxes.append(Box((cyls[-1].centre[0], cyls[-1].centre[1], 1.82), (0.09, 0.1, 0.12), _u(rng, -0.5, 0.5), head))
    bin_ = lib.add(Material("bin", 19.0, noise_amp=0.4, noise_freq=4.0, lines=(0.0, 0.0, 0.1), line_width=0.01,
                            line_dk=0.6), 0.7)
    cyls.append(Cylinder((0.35, 0.35, 0.22), 2, 0.16, 0.22, bin_))
    pipe = lib.add(Material("pipe", 55.0, noise_amp=1.5, noise_freq=3.0), 5.0)
    cyls.append(Cylinder((0.08, D - 0.08, H / 2), 2, 0.03, H / 2, pipe))
    cyls.append(Cylinder((W / 2, D - 0.1, H - 0.12), 0, 0.04, W / 2 - 0.1, pipe))
    # --- ceiling lamps -------------------------------------------------------------------
    lamp = lib.add(Material("lamp", 34.0, noise_amp=1.0, noise_freq=2.0, lines=(0.15, 0.15, 0.0),
                            line_width=0.02, line_dk=-3.0), 2.0)
    for fx, fy in ((0.3, 0.35), (0.7, 0.35), (0.3, 0.7), (0.7, 0.7)):
        boxes.append(Box((fx * W, fy * D, H - 0.025), (0.3, 0.3, 0.025), 0.0, lamp))
    _wall_decor(lib, rng, boxes, W, D, H)
    # --- warm sun patch on the floor and a cold draught in a corner ----------------------
    blobs_c.append((_u(rng, 0.3, 0.7) * W, D - 1.2, 0.0)); blobs_s.append(0.5); blobs_a.append(2.0)
    blobs_c.append((W, 0.0, 0.3)); blobs_s.append(0.6); blobs_a.append(-1.5)
    # --- office: extra cabinets and plants along the walls --------------------------------
    for k in range(n_extra):
        side = k % 2
        m = lib.add(Material(f"cab{k}", _u(rng, 18.0, 26.0), noise_amp=0.6, noise_freq=2.5,
                             lines=(0.0, 0.0, _u(rng, 0.25, 0.5)), line_width=0.02, line_dk=1.0))
        y = (0.15 + 0.2 * k) * D
        x = 0.35 if side == 0 else W - 0.35
        boxes.append(Box((x, y, 0.6), (0.25, 0.3, 0.6), _u(rng, -0.1, 0.1), m))
        plant = lib.add(Material(f"plant{k}", _u(rng, 17.0, 20.0), noise_amp=1.5, noise_freq=6.0))
        cyls.append(Cylinder((_u(rng, 0.3, 0.7) * W, 0.9 if side else D - 0.9, 0.5), 2, 0.22, 0.5, plant))
    lo = np.zeros(3)
    hi = np.array([W, D, H])
    return Scene("room" if n_extra == 0 else "office", lo, hi, (wall, wall, wall2, wall2, floor, ceil),
                 boxes, cyls, lib.mats, np.array(blobs_c, float), np.array(blobs_s, float),
                 np.array(blobs_a, float), seed=int(seed))


def _wall_decor(lib: _MatLib, rng: np.random.Generator, boxes: list[Box], W: float, D: float, H: float) -> None:
    """Posters / pictures and power outlets on the four walls, placed where the wall is free (no
    overlap with windows, doors, shelves already standing against it). Skirting boards are a band
    of the wall material (``band_height``), not geometry."""
    # (wall id, fixed coordinate, along axis) for walls -x, +x, -y, +y
    walls = [(0, 0.0, 1), (1, W, 1), (2, 0.0, 0), (3, D, 0)]

    def occupied(wid: int, lo: float, hi: float, zlo: float, zhi: float) -> bool:
        c, along = walls[wid][1], walls[wid][2]
        n_ax = 0 if along == 1 else 1
        for b in boxes:
            if abs(b.centre[n_ax] - c) > b.half[n_ax] + 0.45:
                continue
            if (b.centre[along] + b.half[along] > lo and b.centre[along] - b.half[along] < hi
                    and b.centre[2] + b.half[2] > zlo and b.centre[2] - b.half[2] < zhi):
                return True
        return False

    placed = 0
    for _ in range(40):
        if placed >= 6:
            break
        wid = int(rng.integers(0, 4))
        c, along = walls[wid][1], walls[wid][2]
        n_ax = 0 if along == 1 else 1
        L = D if along == 1 else W
        hw, hh = _u(rng, 0.2, 0.45), _u(rng, 0.15, 0.35)
        u = _u(rng, hw + 0.3, L - hw - 0.3)
        zc = _u(rng, 1.3, min(2.0, H - hh - 0.3))
        if occupied(wid, u - hw - 0.1, u + hw + 0.1, zc - hh - 0.1, zc + hh + 0.1):
            continue
        m = lib.add(Material(f"poster{placed}", 21.0 + _u(rng, -2.0, 2.0), noise_amp=0.6, noise_freq=4.0,
                             lines=(0.0, 0.0, _u(rng, 0.05, 0.12)), line_width=0.015, line_dk=_u(rng, -1.0, 1.0)))
        ctr, half = [0.0, 0.0, zc], [0.0, 0.0, hh]
        ctr[along], half[along] = u, hw
        ctr[n_ax], half[n_ax] = c + (0.006 if c == 0.0 else -0.006), 0.006
        boxes.append(Box(tuple(ctr), tuple(half), 0.0, m))
        placed += 1
        # a power outlet below some posters (warm: a plugged-in charger)
        if rng.random() < 0.6:
            om = lib.add(Material(f"outlet{placed}", 22.0 + _u(rng, 0.0, 4.0), noise_amp=0.3, noise_freq=8.0))
            oc = list(ctr)
            oc[2] = 0.3
            oh = [0.0, 0.0, 0.045]
            oh[along], oh[n_ax] = 0.06, 0.012
            oc[n_ax] = c + (0.012 if c == 0.0 else -0.012)
            boxes.append(Box(tuple(oc), tuple(oh), 0.0, om))


def _corridor(rng: np.random.Generator, seed: int, path_length: float) -> Scene:
    lib = _MatLib(rng)
    W = 2.4 + _u(rng, -0.1, 0.2)
    H = 2.7 + _u(rng, -0.1, 0.1)
    L = max(12.0, path_length + 8.0)
    wall = lib.add(_WALL, 0.5)
    floor = lib.add(_FLOOR, 0.5)
    ceil = lib.add(_CEIL, 0.5)
    end = lib.add(Material("end_wall", 19.0, noise_amp=0.8, noise_freq=0.7, lines=(0.9, 0.0, 0.0),
                           line_width=0.05, line_dk=1.5), 0.5)
    boxes: list[Box] = []
    cyls: list[Cylinder] = []
    blobs_c, blobs_s, blobs_a = [], [], []
    door = lib.add(Material("door", 20.0, noise_amp=0.3, noise_freq=2.0, lines=(0.45, 0.45, 0.7),
                            line_width=0.03, line_dk=0.8), 1.0)
    door2 = lib.add(Material("door_b", 22.5, noise_amp=0.4, noise_freq=2.0, lines=(0.0, 0.0, 0.5),
                             line_width=0.04, line_dk=-1.0), 1.0)
    rad = lib.add(Material("radiator", 41.0, noise_amp=0.8, noise_freq=2.0, lines=(0.0, 0.06, 0.0),
                           line_width=0.02, line_dk=-5.0), 4.0)
    board = lib.add(Material("board", 20.5, noise_amp=1.2, noise_freq=4.0, lines=(0.3, 0.3, 0.2),
                             line_width=0.02, line_dk=1.5), 0.5)
    ext = lib.add(Material("extinguisher", 18.5, noise_amp=0.4, noise_freq=5.0), 0.5)
    lamp = lib.add(Material("lamp", 33.0, noise_amp=0.8, noise_freq=2.0), 2.0)
    pipe = lib.add(Material("pipe", 46.0, noise_amp=1.0, noise_freq=2.0), 4.0)
    y = 1.2 + _u(rng, 0.0, 0.8)
    k = 0
    while y < L - 1.0:
        left = (k % 2 == 0)
        x = 0.02 if left else W - 0.02
        kind = rng.integers(0, 4)
        if kind <= 1:
            boxes.append(Box((x, y, 1.02), (0.03, 0.46, 1.02), 0.0, door if kind == 0 else door2))
        elif kind == 2:
            xx = 0.06 if left else W - 0.06
            boxes.append(Box((xx, y, 0.5), (0.05, 0.55, 0.3), 0.0, rad))
            blobs_c.append((0.0 if left else W, y, 1.0)); blobs_s.append(0.45); blobs_a.append(2.0)
        else:
            boxes.append(Box((x, y, 1.5), (0.015, 0.5, 0.35), 0.0, board))
            xx = 0.12 if left else W - 0.12
            cyls.append(Cylinder((xx, y + 0.8, 0.3), 2, 0.08, 0.3, ext))
        y += _u(rng, 1.8, 3.2)
        k += 1 + int(rng.integers(0, 2))
    for yy in np.arange(1.0, L - 0.5, 2.2):
        boxes.append(Box((W / 2, float(yy), H - 0.02), (0.25, 0.6, 0.02), 0.0, lamp))
    cyls.append(Cylinder((0.25, L / 2, H - 0.15), 1, 0.05, L / 2 - 0.05, pipe))
    cyls.append(Cylinder((0.42, L / 2, H - 0.12), 1, 0.035, L / 2 - 0.05, lib.add(Material("cold_pipe", 15.0, 0.5, 3.0), 1.0)))
    lo = np.zeros(3)
    hi = np.array([W, L, H])
    return Scene("corridor", lo, hi, (wall, wall, end, end, floor, ceil), boxes, cyls, lib.mats,
                 np.array(blobs_c, float).reshape(-1, 3), np.array(blobs_s, float), np.array(blobs_a, float),
                 seed=int(seed))
