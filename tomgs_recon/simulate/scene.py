"""Synthetic 3-D thermal scenes and a vectorised analytic ray caster.

A scene is the inside of an axis-aligned room or corridor (6 wall faces) holding boxes (rotated
about the vertical axis) and finite cylinders (axis along x, y or z), each with a *material*: a
temperature field made of a base temperature, a vertical gradient, multi-scale smooth noise, grid
lines (tiles, fins, seams) and world-space warm/cold blobs (see :mod:`.texture`).

World frame: metres, **z up** (floor at z = 0). Camera conventions are those of
``tomgs_recon.geometry.camera`` (x right, y down, z forward, z-depth).

:func:`ray_cast` intersects every ray of a frame with every primitive at once (numpy, float32):
ray-plane for the room, the slab method for boxes, the quadratic plus caps for cylinders. Rays use
camera directions with z = 1, so the returned ray parameter ``t`` *is* the z-depth.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tomgs_recon.simulate.texture import fbm3, gaussian_blobs, grid_lines

SCENES = ("room", "corridor", "office")
_BIG = np.float32(1e9)
_EPS = np.float32(1e-4)


@dataclass(frozen=True)
class Material:
    """Temperature field of one surface (all values in kelvin offsets / metres).

    ``temp_c`` base temperature in degC; ``grad`` K per metre along the local up axis (warm air
    rises); ``noise_amp`` K amplitude of fBm with base frequency ``noise_freq`` (1/m) and
    ``octaves``; ``lines`` periods (m) of grid lines along local x, y, z (0 = none) of width
    ``line_width`` (m) and temperature change ``line_dk`` (K); a band (skirting board) of
    ``band_dk`` K below local height ``band_height``."""

    name: str
    temp_c: float
    noise_amp: float = 0.4
    noise_freq: float = 1.5
    octaves: int = 5
    grad: float = 0.0
    lines: tuple[float, float, float] = (0.0, 0.0, 0.0)
    line_width: float = 0.02
    line_dk: float = 0.0
    band_height: float = 0.0
    """skirting band: local z below this height (m) ..."""
    band_dk: float = 0.0
    """... is this much warmer (K; negative = cooler)"""


@dataclass(frozen=True)
class Box:
    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    """rotation about world z, radians"""
    material: int


@dataclass(frozen=True)
class Cylinder:
    centre: tuple[float, float, float]
    axis: int
    """0, 1, 2 = world x, y, z"""
    radius: float
    half_len: float
    material: int


@dataclass
class Scene:
    """Room box [lo, hi] (6 faces: -x +x -y +y -z(floor) +z(ceiling)), objects, blobs."""

    name: str
    lo: np.ndarray
    hi: np.ndarray
    face_materials: tuple[int, int, int, int, int, int]
    boxes: list[Box]
    cylinders: list[Cylinder]
    materials: list[Material]
    blob_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    blob_sigmas: np.ndarray = field(default_factory=lambda: np.zeros(0))
    blob_amps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seed: int = 0

    @property
    def n_surfaces(self) -> int:
        return 6 + len(self.boxes) + len(self.cylinders)

    def surface_material(self) -> np.ndarray:
        """Material index of every surface id (faces, then boxes, then cylinders)."""
        return np.array(list(self.face_materials) + [b.material for b in self.boxes]
                        + [c.material for c in self.cylinders], dtype=np.int64)

    def clearance(self, p: np.ndarray) -> np.ndarray:
        """Lower bound of the distance (m) from points (N, 3) to the nearest surface (walls,
        boxes as bounding spheres of their footprint, cylinders as segments)."""
        p = np.asarray(p, dtype=np.float64)
        d = np.minimum(np.min(p - self.lo, axis=1), np.min(self.hi - p, axis=1))
        for b in self.boxes:
            c, h = np.asarray(b.centre), np.asarray(b.half)
            R = _yaw_matrix(b.yaw)
            q = np.abs((p - c) @ R) - h
            d = np.minimum(d, np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))
        for cy in self.cylinders:
            q = p - np.asarray(cy.centre)
            a = q[:, cy.axis]
            rad = np.linalg.norm(np.delete(q, cy.axis, axis=1), axis=1) - cy.radius
            ax = np.abs(a) - cy.half_len
            d = np.minimum(d, np.hypot(np.maximum(rad, 0), np.maximum(ax, 0)) + np.minimum(np.maximum(rad, ax), 0))
        return d


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------
# Ray casting
# ------------------------------------------------------------------------------------------
@dataclass
class RayBundle:
    """Camera rays (z = 1) of every pixel, stored tile-major so objects can be culled per tile.

    ``dirs`` (3, M) float32 camera-frame directions of the padded image in tile order;
    ``tile_dir`` (T, 3) unit centre direction and ``tile_half`` (T,) half-angle (rad) of each
    tile's ray cone; ``image_index`` (M,) flat index of each ray in the padded image.
    """

    dirs: np.ndarray
    tile_dir: np.ndarray
    tile_half: np.ndarray
    image_index: np.ndarray
    tile_px: int
    height: int
    width: int
    padded: tuple[int, int]

    def to_image(self, values: np.ndarray) -> np.ndarray:
        """(H, W) image of per-ray values given in tile order."""
        hp, wp = self.padded
        img = np.empty(hp * wp, values.dtype)
        img[self.image_index] = values
        return img.reshape(hp, wp)[: self.height, : self.width]


def make_ray_bundle(x: np.ndarray, y: np.ndarray, tile: int = 16) -> RayBundle:
    """Bundle from normalised camera coordinates ``x, y`` (Hp, Wp) of a padded pixel grid whose
    size is a multiple of ``tile``; the caller crops to the true (H, W) with ``height/width``."""
    hp, wp = x.shape
    ty, tx = hp // tile, wp // tile
    idx = np.arange(hp * wp).reshape(ty, tile, tx, tile).transpose(0, 2, 1, 3).reshape(-1)
    d = np.stack([x.reshape(-1)[idx], y.reshape(-1)[idx], np.ones(idx.size)], axis=0)
    dn = d / np.linalg.norm(d, axis=0, keepdims=True)
    dt = dn.reshape(3, ty * tx, tile * tile)
    c = dt.mean(axis=2)
    c /= np.linalg.norm(c, axis=0, keepdims=True)
    cosang = np.einsum("kt,ktp->tp", c, dt)
    half = np.arccos(np.clip(cosang.min(axis=1), -1, 1)) + 1e-4
    return RayBundle(d.astype(np.float32), c.T.copy(), half, idx, tile, hp, wp, (hp, wp))


def _cull(bundle: RayBundle, R_wc: np.ndarray, o: np.ndarray, centre, radius: float) -> np.ndarray | None:
    """Ray indices (tile order) whose tile cone may meet the sphere (centre, radius); None = all."""
    cc = R_wc.T @ (np.asarray(centre, float) - o)
    dist = float(np.linalg.norm(cc))
    if dist <= radius * 1.01:
        return None
    if cc[2] < -radius:   # entirely behind the camera
        return np.zeros(0, np.int64)
    ang = np.arccos(np.clip(bundle.tile_dir @ (cc / dist), -1, 1))
    sel = np.nonzero(ang <= bundle.tile_half + np.arcsin(min(1.0, radius / dist)))[0]
    p = bundle.tile_px * bundle.tile_px
    return (sel[:, None] * p + np.arange(p)[None, :]).reshape(-1)


def ray_cast(scene: Scene, T_wc: np.ndarray, bundle: RayBundle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of every ray of ``bundle`` seen from camera pose ``T_wc``.

    Returns (tile order) ``t`` (M,) float32 = z-depth (rays have camera z = 1), ``sid`` (M,)
    int32 surface id, ``local`` (3, M) float32 hit point in the primitive's own frame (texture
    coordinates). The camera must be inside the room and outside every object. Objects are
    culled per 16x16 tile with bounding spheres, so small objects cost only their screen area.
    """
    R = np.asarray(T_wc[:3, :3], np.float64)
    o64 = np.asarray(T_wc[:3, 3], np.float64)
    o = o64.astype(np.float32)
    d = (R.astype(np.float32) @ bundle.dirs)          # (3, M) world directions
    M = d.shape[1]
    # --- room interior: exit distance of the slab box ------------------------------------
    lo, hi = scene.lo.astype(np.float32), scene.hi.astype(np.float32)
    t = np.full(M, _BIG, np.float32)
    sid = np.zeros(M, np.int32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            da = d[ax]
            ta = np.where(da > 0, (hi[ax] - o[ax]) / da, (lo[ax] - o[ax]) / da)
            ta = np.where(np.abs(da) < 1e-12, _BIG, ta)
            better = ta < t
            t = np.where(better, ta, t)
            sid = np.where(better, 2 * ax + (da > 0), sid).astype(np.int32)
    local = o[:, None] + t[None, :] * d               # the room's frame is the world frame
    # --- boxes: slab method in the box frame ---------------------------------------------
    for k, b in enumerate(scene.boxes):
        idx = _cull(bundle, R, o64, b.centre, float(np.linalg.norm(b.half)))
        if idx is not None and idx.size == 0:
            continue
        dk = d if idx is None else d[:, idx]
        tk = t if idx is None else t[idx]
        Rb = _yaw_matrix(b.yaw).astype(np.float32)
        ol = Rb.T @ (o - np.asarray(b.centre, np.float32))
        dl = Rb.T @ dk
        h = np.asarray(b.half, np.float32)
        tn = np.full(dk.shape[1], -_BIG, np.float32)
        tf = np.full(dk.shape[1], _BIG, np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            for ax in range(3):
                inv = np.float32(1.0) / dl[ax]
                t1 = (-h[ax] - ol[ax]) * inv
                t2 = (h[ax] - ol[ax]) * inv
                par = ~np.isfinite(inv)   # ray parallel to this slab: inside or never
                inside = np.abs(ol[ax]) <= h[ax]
                t1 = np.where(par, np.where(inside, -_BIG, _BIG), t1)
                t2 = np.where(par, np.where(inside, _BIG, -_BIG), t2)
                tn = np.maximum(tn, np.minimum(t1, t2))
                tf = np.minimum(tf, np.maximum(t1, t2))
        hit = (tn <= tf) & (tn > _EPS) & (tn < tk)
        if not hit.any():
            continue
        j = np.nonzero(hit)[0]
        gj = j if idx is None else idx[j]
        t[gj] = tn[j]
        sid[gj] = 6 + k
        local[:, gj] = ol[:, None] + tn[j][None, :] * dl[:, j]
    # --- cylinders: side (quadratic) and the two caps -------------------------------------
    base = 6 + len(scene.boxes)
    for k, c in enumerate(scene.cylinders):
        idx = _cull(bundle, R, o64, c.centre, float(np.hypot(c.radius, c.half_len)))
        if idx is not None and idx.size == 0:
            continue
        dk = d if idx is None else d[:, idx]
        tk = t if idx is None else t[idx]
        ol = o - np.asarray(c.centre, np.float32)
        a = c.axis
        i1, i2 = [i for i in range(3) if i != a]
        A = dk[i1] * dk[i1] + dk[i2] * dk[i2]
        B = 2.0 * (dk[i1] * ol[i1] + dk[i2] * ol[i2])
        C = np.float32(ol[i1] ** 2 + ol[i2] ** 2 - c.radius ** 2)
        disc = B * B - 4.0 * A * C
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-B - np.sqrt(np.maximum(disc, 0))) / (2.0 * A)
            za = ol[a] + ts * dk[a]
            side_ok = (disc > 0) & (A > 1e-12) & (ts > _EPS) & (np.abs(za) <= c.half_len)
            tc = np.where(side_ok, ts, _BIG)
            for sgn in (-1.0, 1.0):
                tcap = (sgn * c.half_len - ol[a]) / dk[a]
                p1 = ol[i1] + tcap * dk[i1]
                p2 = ol[i2] + tcap * dk[i2]
                cap_ok = np.isfinite(tcap) & (tcap > _EPS) & (p1 * p1 + p2 * p2 <= c.radius ** 2)
                tc = np.where(cap_ok & (tcap < tc), tcap, tc)
        hit = tc < tk
        if not hit.any():
            continue
        j = np.nonzero(hit)[0]
        gj = j if idx is None else idx[j]
        t[gj] = tc[j]
        sid[gj] = base + k
        # local frame: the cylinder axis becomes local z so 'grad' and 'lines[2]' run along it
        pl = ol[:, None] + tc[j][None, :] * dk[:, j]
        local[:, gj] = pl[[i1, i2, a]]
    return t, sid, local.astype(np.float32, copy=False)


def surface_temperature(scene: Scene, sid: np.ndarray, local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Temperature (degC, float32) of hit points: base + gradient + fBm + grid lines + blobs.

    ``sid`` (M,) surface ids, ``local`` (3, M) primitive-frame and ``world`` (M, 3) hit points.

    Per-pixel material parameters are gathered from lookup tables by surface id, so the whole
    frame is evaluated in one vectorised pass (one fBm call with per-pixel frequency and seed).
    """
    mats = scene.materials
    smat = scene.surface_material()
    m = smat[sid]
    tab = lambda f: np.array([f(mt) for mt in mats], dtype=np.float32)[m]  # noqa: E731
    base, amp, freq, grad = tab(lambda q: q.temp_c), tab(lambda q: q.noise_amp), tab(lambda q: q.noise_freq), tab(lambda q: q.grad)
    lw, ldk = tab(lambda q: q.line_width), tab(lambda q: q.line_dk)
    periods = np.array([mt.lines for mt in mats], dtype=np.float32)[m]
    # per-surface offset into the noise lattice: different objects of one material look different
    offs = np.asarray(sid, np.float32) * np.float32(13.37)
    n = fbm3(local * freq[None, :] + offs[None, :], octaves=max(mt.octaves for mt in mats), seed=scene.seed)
    T = base + amp * n
    # vertical gradient along the local up axis (z; for the room: height above the floor)
    T += grad * local[2]
    lines = np.zeros_like(T)
    for ax in range(3):
        lines = np.maximum(lines, grid_lines(local[ax], periods[:, ax], lw))
    T += ldk * lines
    bh, bdk = tab(lambda q: q.band_height), tab(lambda q: q.band_dk)
    T += bdk * np.clip((bh - local[2]) / 0.004 + 0.5, 0.0, 1.0)   # ~4 mm soft edge
    if len(scene.blob_amps):
        T += gaussian_blobs(world, scene.blob_centres, scene.blob_sigmas, scene.blob_amps)
    return T.astype(np.float32)
