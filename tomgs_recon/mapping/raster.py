"""Differentiable EWA splatting of 3-D Gaussians: one functional entry point, three backends.

``rasterize(means, quats, scales, opacities, gray, T_cw, K, width, height, backend, bg)`` renders a
gray image, the expected depth and the alpha of a set of 3-D Gaussians seen by a pinhole camera and
returns a :class:`RenderOutput`. Everything is differentiable w.r.t. ``means``, ``quats``,
``scales``, ``opacities`` and ``gray`` (and ``bg`` if it is a tensor).

Backends (all produce the same numbers up to floating-point rounding):

* ``"torch"`` -- :mod:`.raster_torch`, pure PyTorch reference, dense per 16x16 tile, autograd.
* ``"cpu"``   -- :mod:`.raster_cpu`, numba forward *and* hand-written backward compositing kernels.
* ``"gsplat"``-- :mod:`.raster_gsplat`, ``gsplat.rasterization`` on CUDA tensors (optional extra).
* ``"auto"``  -- ``gsplat`` when the inputs are CUDA tensors and gsplat imports, otherwise ``cpu``
  (CPU tensors) or ``torch`` (CUDA tensors without gsplat).

Conventions (shared by all backends, aligned with gsplat 1.5.3, see
docs/splatting.md §1-3):

* Camera: ``T_cw`` world-to-camera 4x4, ``K`` OpenCV intrinsics -- pixel (u, v) has its centre at
  image coordinate (u, v) (:mod:`tomgs_recon.geometry.camera`). gsplat puts pixel centres at +0.5;
  the gsplat wrapper shifts ``cx, cy`` by +0.5 on the way in and ``means2d`` by -0.5 on the way out.
* Projection (EWA): 2-D covariance ``J W Sigma W^T J^T + eps2d * I`` (eps2d = 0.3 px^2 blur), the
  Jacobian evaluated with the view-frustum clamp of gsplat (1.3 x half field of view); Gaussians
  with camera depth ``z < near_plane`` (0.01) or ``z > far_plane``, non-positive determinant or a
  bounding box ``mean +- radius`` entirely outside the image are culled (radius 0).
  Radius per axis = ceil(3.33 sigma_axis); ``radii`` reports the larger of the two axes.
* Compositing, front to back in increasing camera depth, per pixel: ``sigma = 1/2 d^T Sigma2^-1 d``,
  ``alpha = min(0.999, o exp(-sigma))``; contributions with ``alpha < 1/255`` or ``sigma < 0`` are
  skipped; the pixel stops *before* the Gaussian that would bring transmittance to ``<= 1e-4``.
  Because ``alpha >= 1/255`` already implies a Mahalanobis distance below 3.33, tile binning never
  changes a pixel value: the backends agree exactly, whatever their binning.
* Outputs: ``gray = sum w_i g_i + T bg``, ``depth_acc = sum w_i z_i``,
  ``depth = depth_acc / max(alpha, 1e-10)`` (exactly 0 where nothing contributes, since every
  contribution has alpha >= 1/255), ``alpha = 1 - T``.
* ``means2d.grad`` (after ``backward``) is the signed gradient w.r.t. the 2-D means in pixels;
  ``absgrad()`` is the per-Gaussian sum over pixels of ``|d loss / d mean2d|`` contributed by each
  pixel, x and y separately (AbsGS "homodirectional" gradient, gsplat ``absgrad``). Multiply by
  (W/2, H/2) for Inria NDC units.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from tomgs_recon.errors import InputError

BACKENDS = ("torch", "cpu", "gsplat")


@dataclass(frozen=True)
class RasterConfig:
    """Rasterizer constants (defaults = gsplat 1.5.3 ``rasterization`` defaults, docs/splatting.md §2-3)."""

    eps2d: float = 0.3
    """2-D low-pass blur added to the projected covariance (px^2), gsplat"""
    near_plane: float = 0.01
    """cull Gaussians closer than this camera depth, gsplat default"""
    far_plane: float = 1e10
    """cull Gaussians farther than this, gsplat default"""
    radius_sigmas: float = 3.33
    """screen radius = ceil(3.33 sigma) per axis, gsplat 1.5.3"""
    alpha_max: float = 0.999
    """alpha clamp (gsplat 0.999; Inria 3DGS uses 0.99)"""
    alpha_min: float = 1.0 / 255.0
    """contributions below this alpha are skipped (gsplat, 3DGS)"""
    t_min: float = 1e-4
    """stop compositing before transmittance drops to <= t_min"""
    tile_size: int = 16
    """tile edge in pixels (gsplat default 16)"""
    fov_clamp: float = 1.3
    """Jacobian evaluated with x/z, y/z clamped to 1.3 x half-FoV, gsplat"""


class AbsGradBuffer:
    """Per-Gaussian accumulator of |per-pixel 2-D mean gradients|, filled by a backend's backward."""

    def __init__(self, n: int, dtype: torch.dtype, device: torch.device | str = "cpu"):
        self.value = torch.zeros((n, 2), dtype=dtype, device=device)
        self.filled = False

    def add_(self, ids: torch.Tensor, contrib: torch.Tensor) -> None:
        self.value.index_add_(0, ids, contrib.to(self.value.dtype))
        self.filled = True

    def set_(self, value: torch.Tensor) -> None:
        self.value = value.detach().to(self.value.dtype)
        self.filled = True


@dataclass
class RenderOutput:
    """Result of :func:`rasterize` (all image tensors ``[H, W]``, per-Gaussian tensors ``[N, ...]``)."""

    gray: torch.Tensor
    """rendered gray value, background ``bg`` blended by transmittance"""
    depth: torch.Tensor
    """expected z-depth sum(w z)/sum(w); 0 where nothing contributes"""
    alpha: torch.Tensor
    """accumulated opacity 1 - T"""
    depth_acc: torch.Tensor
    """accumulated depth sum(w z) (gsplat 'D')"""
    means2d: torch.Tensor
    """[N,2] projected means (OpenCV pixels); .grad after backward"""
    radii: torch.Tensor
    """[N] int32 screen radius in px (max over axes); 0 = culled"""
    backend: str = "torch"
    _absgrad: AbsGradBuffer | Callable[[], torch.Tensor] | None = field(default=None, repr=False)

    @property
    def visible(self) -> torch.Tensor:
        """Bool [N]: Gaussians not culled by the projection (``radii > 0``)."""
        return self.radii > 0

    def absgrad(self) -> torch.Tensor:
        """[N,2] sum over pixels of |d loss/d mean2d| per pixel (x, y separately).

        Filled by ``loss.backward()`` through this render (zeros before that, and for Gaussians that
        touched no pixel). Accumulates over several backward passes, like ``.grad``.
        """
        buf = self._absgrad
        if callable(buf):
            return buf()
        if buf is None:
            return torch.zeros_like(self.means2d.detach())
        return buf.value


@dataclass
class Projection:
    """EWA-projected Gaussians (torch, differentiable except the integer/bool fields)."""

    means2d: torch.Tensor
    """[N,2] pixel coordinates (OpenCV centres)"""
    conics: torch.Tensor
    """[N,3] inverse 2-D covariance (a, b, c): [[a, b], [b, c]]"""
    depths: torch.Tensor
    """[N] camera z of the mean"""
    cov2d: torch.Tensor
    """[N,3] blurred 2-D covariance (xx, xy, yy)"""
    radius_xy: torch.Tensor
    """[N,2] int64 per-axis screen radius; 0 where culled"""
    valid: torch.Tensor
    """[N] bool, not culled"""


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N,3,3] from (w, x, y, z) quaternions [N,4] (normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """3DGS eq. (6): world covariance Sigma = R S S^T R^T from rotation R(q) and scales S (Kerbl 2023)."""
    M = quat_to_rotmat(quats) * scales[..., None, :]
    return M @ M.transpose(-1, -2)


def ewa_project_covariance(cov_c: torch.Tensor, p_c: torch.Tensor, fx: float, fy: float,
                           cx: float, cy: float, width: int, height: int,
                           fov_clamp: float = 1.3) -> torch.Tensor:
    """3DGS eq. (5) / EWA (Zwicker 2001): 2-D covariance J Sigma_c J^T of camera-frame Gaussians.

    ``J`` is the Jacobian of the perspective projection at the camera-frame mean ``p_c``, with
    x/z, y/z clamped to ``fov_clamp`` x the half field of view as gsplat does (off-screen means).
    Returns [N,2,2] (without the eps2d blur).
    """
    x, y, z = p_c.unbind(-1)
    # gsplat `_persp_proj`: limits use gsplat's +0.5 principal point; 0.3 = fov_clamp - 1
    cxg, cyg = cx + 0.5, cy + 0.5
    tan_fx, tan_fy = 0.5 * width / fx, 0.5 * height / fy
    ext = fov_clamp - 1.0
    lim_xp, lim_xn = (width - cxg) / fx + ext * tan_fx, cxg / fx + ext * tan_fx
    lim_yp, lim_yn = (height - cyg) / fy + ext * tan_fy, cyg / fy + ext * tan_fy
    tx = z * torch.clamp(x / z, min=-lim_xn, max=lim_xp)
    ty = z * torch.clamp(y / z, min=-lim_yn, max=lim_yp)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / (z * z), zero, fy / z, -fy * ty / (z * z)], -1)
    J = J.reshape(z.shape + (2, 3))
    return J @ cov_c @ J.transpose(-1, -2)


def project_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                      T_cw: torch.Tensor, K: torch.Tensor, width: int, height: int,
                      cfg: RasterConfig) -> Projection:
    """Project 3-D Gaussians to screen space: means, blurred 2-D covariance, conic, radius, culling."""
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    p_c = means @ R.T + t
    z = p_c[:, 2]
    with torch.no_grad():
        in_depth = (z > cfg.near_plane) & (z < cfg.far_plane)
    # keep the graph finite for culled Gaussians (their outputs are masked out later)
    one = torch.ones_like(z)
    p_safe = torch.where(in_depth[:, None], p_c, torch.stack([torch.zeros_like(z), torch.zeros_like(z), one], -1))
    zs = p_safe[:, 2]
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    cov_c = R @ covariance_3d(quats, scales) @ R.T
    cov2 = ewa_project_covariance(cov_c, p_safe, fx, fy, cx, cy, width, height, cfg.fov_clamp)
    a = cov2[:, 0, 0] + cfg.eps2d
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + cfg.eps2d
    det = a * c - b * b
    with torch.no_grad():
        ok = in_depth & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    u = fx * p_safe[:, 0] / zs + cx
    v = fy * p_safe[:, 1] / zs + cy
    means2d = torch.stack([u, v], -1)
    with torch.no_grad():
        rx = torch.ceil(cfg.radius_sigmas * torch.sqrt(a.clamp_min(0)))
        ry = torch.ceil(cfg.radius_sigmas * torch.sqrt(c.clamp_min(0)))
        inside = ((u + rx > -0.5) & (u - rx < width - 0.5) & (v + ry > -0.5) & (v - ry < height - 0.5))
        valid = ok & inside & torch.isfinite(u) & torch.isfinite(v)
        rxy = torch.stack([rx, ry], -1).nan_to_num(0.0).clamp(0, 1e7).to(torch.int64)
        rxy = rxy * valid[:, None]
    return Projection(means2d=means2d, conics=conics, depths=z, cov2d=torch.stack([a, b, c], -1),
                      radius_xy=rxy, valid=valid)


def _as_tensor(x, dtype: torch.dtype, device, name: str, shape: tuple) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
    x = x.to(dtype=dtype, device=device)
    if tuple(x.shape) != shape:
        raise InputError(f"rasterize: {name} has shape {tuple(x.shape)}, expected {shape}")
    return x


def check_inputs(means, quats, scales, opacities, gray, T_cw, K, width, height):
    """Validate shapes; return (quats, scales, opacities, gray, T_cw, K) in ``means``' dtype/device."""
    if not isinstance(means, torch.Tensor) or means.ndim != 2 or means.shape[1] != 3:
        raise InputError(f"rasterize: means must be a torch tensor [N,3], got {getattr(means, 'shape', type(means))}")
    if not means.is_floating_point():
        raise InputError(f"rasterize: means must be floating point, got {means.dtype}")
    n = means.shape[0]
    if int(width) <= 0 or int(height) <= 0:
        raise InputError(f"rasterize: image size must be positive, got {width}x{height}")
    for name, x, shp in (("quats", quats, (n, 4)), ("scales", scales, (n, 3)),
                         ("opacities", opacities, (n,)), ("gray", gray, (n,))):
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != shp:
            raise InputError(f"rasterize: {name} must be a tensor of shape {shp}, got {getattr(x, 'shape', type(x))}")
    T = _as_tensor(T_cw, means.dtype, means.device, "T_cw", (4, 4)).detach()
    Km = _as_tensor(K, means.dtype, means.device, "K", (3, 3)).detach()
    rest = [x.to(dtype=means.dtype, device=means.device) for x in (quats, scales, opacities, gray)]
    return (*rest, T, Km)


def gsplat_available() -> bool:
    """True when gsplat imports and CUDA is available (without building its extension)."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def resolve(backend: str = "auto") -> tuple[str, torch.device]:
    """The one backend policy: ``(backend, device)`` for a stage that is about to place tensors.

    * ``auto``: ``gsplat`` on CUDA when CUDA and gsplat are present, else the numba ``cpu``
      rasterizer (``torch`` if numba is missing), both on the CPU;
    * ``gsplat``: CUDA + gsplat required (:class:`InputError` otherwise);
    * ``torch``: the reference backend, on CUDA when available, else the CPU;
    * ``cpu``: the numba rasterizer on the CPU.

    Map, render and mesh all call this, then create their tensors on the returned device.
    """
    if backend != "auto" and backend not in BACKENDS:
        raise InputError(f"unknown rasterizer backend {backend!r} (choose auto, {', '.join(BACKENDS)})")
    cuda = torch.cuda.is_available()
    if backend == "gsplat" or (backend == "auto" and gsplat_available()):
        if not cuda:
            raise InputError("--backend gsplat needs a CUDA GPU and torch with CUDA (use auto, cpu or torch)")
        if not gsplat_available():
            raise InputError("--backend gsplat needs the gsplat package (pip install -e '.[gpu]')")
        return "gsplat", torch.device("cuda")
    if backend == "torch":
        return "torch", torch.device("cuda" if cuda else "cpu")
    if backend == "auto":
        try:
            from tomgs_recon.mapping import raster_cpu  # noqa: F401  (numba present)
        except ImportError:
            return "torch", torch.device("cpu")
    return "cpu", torch.device("cpu")


def resolve_backend(backend: str, device: torch.device | str = "cpu") -> str:
    """The backend :func:`rasterize` uses for tensors already on ``device`` (``auto`` follows
    :func:`resolve`'s policy for that device); validates the name."""
    if backend == "auto":
        if torch.device(device).type == "cuda":
            return "gsplat" if gsplat_available() else "torch"
        return "cpu"
    if backend not in BACKENDS:
        raise InputError(f"rasterize: unknown backend {backend!r} (choose auto, {', '.join(BACKENDS)})")
    return backend


def _backend_fn(name: str):
    if name == "torch":
        from .raster_torch import rasterize_torch
        return rasterize_torch
    if name == "cpu":
        from .raster_cpu import rasterize_cpu
        return rasterize_cpu
    from .raster_gsplat import rasterize_gsplat
    return rasterize_gsplat


def rasterize(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
              gray: torch.Tensor, T_cw, K, width: int, height: int, backend: str = "auto",
              bg: float | torch.Tensor = 0.0, cfg: RasterConfig | None = None) -> RenderOutput:
    """Render gray, expected depth and alpha of N Gaussians (see module docstring for conventions).

    ``scales`` and ``opacities`` are already activated (exp / sigmoid), ``quats`` are (w, x, y, z)
    and need not be normalised. ``T_cw`` [4,4] and ``K`` [3,3] may be numpy or torch (no gradient).
    """
    cfg = cfg or RasterConfig()
    quats, scales, opacities, gray, T, Km = check_inputs(means, quats, scales, opacities, gray, T_cw, K,
                                                         width, height)
    name = resolve_backend(backend, means.device)
    return _backend_fn(name)(means, quats, scales, opacities, gray, T, Km, int(width), int(height),
                             bg, cfg)


def finish_output(color_acc: torch.Tensor, depth_acc: torch.Tensor, alpha: torch.Tensor,
                  proj: Projection, bg, backend: str, absbuf) -> RenderOutput:
    """Blend the background and normalise depth (shared by the torch and cpu backends)."""
    gray = color_acc + (1.0 - alpha) * bg
    depth = depth_acc / alpha.clamp_min(1e-10)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    radii = proj.radius_xy.max(dim=-1).values.to(torch.int32)
    return RenderOutput(gray=gray, depth=depth, alpha=alpha, depth_acc=depth_acc, means2d=means2d,
                        radii=radii, backend=backend, _absgrad=absbuf)


def rasterize_with(project, composite, backend: str, means, quats, scales, opacities, gray, T_cw, K,
                   width, height, bg, cfg: RasterConfig) -> RenderOutput:
    """Project, composite and finish one view with a backend's ``project``/``composite`` pair."""
    proj = project(means, quats, scales, T_cw, K, width, height, cfg)
    buf = AbsGradBuffer(means.shape[0], means.dtype, means.device)
    color, depth_acc, alpha = composite(proj, opacities, gray, width, height, cfg, buf)
    return finish_output(color, depth_acc, alpha, proj, bg, backend, buf)


def tile_grid(width: int, height: int, tile: int) -> tuple[int, int]:
    """Number of tiles (tiles_x, tiles_y) covering the image."""
    return math.ceil(width / tile), math.ceil(height / tile)


def random_scene(n: int, width: int, height: int, seed: int = 0, dtype: torch.dtype = torch.float32,
                 depth_range: tuple[float, float] = (2.0, 6.0), px_sigma: tuple[float, float] = (0.8, 4.0),
                 opacity_range: tuple[float, float] = (0.2, 0.95), focal: float | None = None):
    """Random Gaussians inside the view frustum, for tests and benchmarks.

    Returns ``(means, quats, scales, opacities, gray, T_cw, K)`` with an identity pose, focal
    ``focal`` (default = width) and world scales chosen so the screen sigma lies in ``px_sigma``.
    """
    g = torch.Generator().manual_seed(seed)
    f = float(focal or width)
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    z = torch.empty(n, dtype=torch.float64).uniform_(*depth_range, generator=g)
    u = torch.rand(n, generator=g, dtype=torch.float64) * (width + 8) - 4.5
    v = torch.rand(n, generator=g, dtype=torch.float64) * (height + 8) - 4.5
    means = torch.stack([(u - K[0, 2]) * z / f, (v - K[1, 2]) * z / f, z], -1)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    sig = torch.empty(n, 3, dtype=torch.float64).uniform_(*px_sigma, generator=g)
    scales = sig * z[:, None] / f * torch.empty(n, 3, dtype=torch.float64).uniform_(0.5, 1.0, generator=g)
    opac = torch.empty(n, dtype=torch.float64).uniform_(*opacity_range, generator=g)
    gray = torch.rand(n, generator=g, dtype=torch.float64)
    T_cw = torch.eye(4, dtype=dtype)
    return (means.to(dtype), quats.to(dtype), scales.to(dtype), opac.to(dtype), gray.to(dtype), T_cw, K)
