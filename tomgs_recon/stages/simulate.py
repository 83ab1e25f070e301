"""Stage runner of ``tomgs simulate``: render a synthetic raw thermal sequence into a folder.

Layout of ``OUT`` (what ``tomgs ingest OUT WS`` and the evaluation read)::

    OUT/thermal/NNNNNN.png     raw 14-bit counts, uint16 PNG
    OUT/times.txt              one timestamp (s) per line
    OUT/calib.yaml             plain YAML: fx fy cx cy width height distortion_model radtan k1 k2 p1 p2
    OUT/groundtruth.txt        TUM ``t tx ty tz qx qy qz qw``, camera-to-world
    OUT/depth/NNNNNN.npy       float32 z-depth GT (m) of the rendered pixels (every ``depth_every``-th frame)
    OUT/prior/NNNNNN.npy|png   simulated monocular disparity (+ meta.json: kind, metric, format, scale)
    OUT/ffc.txt                FFC bursts: first and last frozen frame per line (empty without --ffc)
    OUT/sim.json               full configuration + figures (lets a rerun with equal settings skip)
    OUT/README.md, OUT/LICENSE

The whole folder is written inside :func:`atomic_dir`, so a killed run leaves no ``OUT``.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from tomgs_formats.calibration import Calibration, write_calibration
from tomgs_formats.depthmaps import write_depth
from tomgs_formats.images import write_png
from tomgs_formats.radiometry import write_float_image
from tomgs_formats.manifest import StageResult
from tomgs_formats.trajectory import write_tum
from tomgs_formats.outputs import check_output_dir, read_marker, write_marker
from tomgs_formats.priors import write_external_meta
from tomgs_formats.sequence import SIM_MARKER, SequenceFolder
from tomgs_formats.workspace import atomic_dir, write_text_atomic
from tomgs_recon.errors import InputError
from tomgs_recon.simulate import SimConfig, SimSequence, simulate_sequence
from tomgs_recon.simulate.sensor import SensorConfig
from tomgs_recon.stages import checks
from tomgs_recon.stages.progress import progress_bar

PRIOR_FORMATS = ("npy", "png16")
PNG16_LEVELS = 2000.0   # png16 priors: stored value of the largest disparity is at most this


@dataclass
class SimulateConfig:
    """Stage options on top of :class:`SimConfig` (file formats, what to write)."""

    sim: SimConfig = field(default_factory=SimConfig)
    """what to simulate"""
    prior_format: str = "npy"
    """'npy' float32 or 'png16' (value = png / scale, see meta.json)"""
    depth_every: int = 1
    """write GT depth for every k-th frame (1 = all); keeps samples small"""
    depth_preview: bool = False
    """colour PNG beside each depth .npy"""
    temperature: bool = False
    """write per-pixel ground-truth temperature (kelvin, float32 .npy)"""
    command: str = ""
    """the command line, recorded in README.md"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("prior_format", self.prior_format, PRIOR_FORMATS)
        checks.at_least("depth_every", self.depth_every, 1)


def png16_scale(max_value: float, levels: float = PNG16_LEVELS) -> float:
    """Round scale (1, 2 or 5 x 10^k) with ``max_value * scale <= levels``: disparity is stored
    to ~1/``levels`` of its maximum, far below a network's error, and the PNG stays compact."""
    if not np.isfinite(max_value) or max_value <= 0:
        return 1.0
    target = levels / max_value
    k = np.floor(np.log10(target))
    cands = [m * 10.0 ** e for e in (k - 1, k) for m in (1.0, 2.0, 5.0)]
    return float(max(c for c in cands if c <= target))


def run(out_dir: str | Path, cfg: SimulateConfig | SimConfig, force: bool = False) -> StageResult:
    """Simulate ``cfg.sim`` and write the sequence folder ``out_dir`` atomically (a bare
    :class:`SimConfig` is accepted and written with the default file options)."""
    if isinstance(cfg, SimConfig):
        cfg = SimulateConfig(sim=cfg)
    out = Path(out_dir)
    cfg.check()
    params = _params(cfg)
    check_output_dir(out, SIM_MARKER)  # never a workspace, nor a folder tomgs did not write
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: exists and is not a folder")
        prev = read_marker(out, SIM_MARKER)
        if prev is not None:
            if not force and prev.get("params") == params:
                return StageResult("simulate", dict(prev.get("figures", {})), skipped=True)
        elif any(out.iterdir()):
            raise InputError(f"{out}: folder exists and is not a simulated sequence (no {SIM_MARKER}); "
                             "choose a new OUT")
    t0 = time.perf_counter()
    with progress_bar("simulate render") as bar:
        sim = replace(cfg.sim, keep_temperature=True) if cfg.temperature else cfg.sim
        seq = simulate_sequence(sim, progress=lambda i: bar(i + 1, cfg.sim.frames, ""))
    t_render = time.perf_counter() - t0
    with atomic_dir(out) as tmp:
        write_sequence(tmp, seq, cfg)
        figures = dict(seq.figures)
        figures["render_s"] = round(t_render, 2)
        figures["ms_per_frame"] = round(1000 * t_render / cfg.sim.frames, 1)
        figures["total_s"] = round(time.perf_counter() - t0, 2)
        if cfg.temperature:   # the sensor's linear response at 20 degC (its Planck curve, linearised)
            kpc = 1.0 / cfg.sim.sensor.counts_per_kelvin
            figures["kelvin_per_count"] = round(kpc, 6)
            figures["kelvin_offset"] = round(293.15 - cfg.sim.sensor.offset_counts * kpc, 4)
        write_marker(tmp, SIM_MARKER, {"params": params, "figures": figures})
    return StageResult("simulate", figures, skipped=False, seconds=time.perf_counter() - t0)


def _params(cfg: SimulateConfig) -> dict:
    d = asdict(cfg)
    d.pop("command", None)
    d["sim"].pop("workers", None)      # thread count never changes the output
    return _as_json(d)   # tuples -> lists, so it compares equal to what the marker reads back


def _as_json(v):
    if isinstance(v, dict):
        return {str(k): _as_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_as_json(x) for x in v]
    return v


def write_sequence(root: Path, seq: SimSequence, cfg: SimulateConfig) -> None:
    """Write every file of the sequence under ``root`` (already a temporary folder)."""
    n = len(seq.raw)
    cam = seq.camera
    scale = png16_scale(float(seq.prior_disp.max())) if cfg.prior_format == "png16" else None
    out = SequenceFolder(root)
    with progress_bar("simulate write") as bar:
        for i in range(n):
            write_png(out.thermal(i), seq.raw[i])
            if cfg.temperature and seq.temperature is not None:   # ground truth in kelvin
                write_float_image(out.temperature(i), seq.temperature[i] + 273.15)
            if i % cfg.depth_every == 0:
                write_depth(out.depth(i), seq.depth[i], preview=cfg.depth_preview)
            if scale is None:   # float32 .npy (the depth-map writer; values are disparity here)
                write_depth(out.prior(i), seq.prior_disp[i], preview=False)
            else:
                q = np.clip(np.rint(seq.prior_disp[i] * scale), 1, 65535).astype(np.uint16)
                write_png(out.prior(i, ".png"), q)
            bar(i + 1, n, "")
    meta = {"model": "simulated", "kind": "disparity", "metric": False, "format": cfg.prior_format,
            "weights_sha1": None,
            "note": "simulated relative-depth network: per-frame affine (scale, shift) of blurred, noisy "
                    "inverse depth with a smooth shape error; frozen frames repeat the previous prior"}
    if scale is not None:
        meta["scale"] = scale
        meta["value"] = "disparity = png / scale"
    write_external_meta(out.prior_dir, meta)
    write_text_atomic(out.times_txt, "".join(f"{t:.9f}\n" for t in seq.timestamps))
    k = seq.distortion
    write_calibration(out.calib_yaml, Calibration(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                                                       "radtan", [float(x) for x in k]))
    write_tum(out.groundtruth_txt, seq.timestamps, seq.T_wc)
    lines = ["# FFC bursts (0-based, inclusive): first_frozen last_frozen; a frozen frame repeats the "
             "frame before first_frozen"]
    lines += [f"{a} {b}" for a, b in seq.ffc_events]
    write_text_atomic(out.ffc_txt, "\n".join(lines) + "\n")
    write_text_atomic(out.readme_md, readme_text(seq, cfg))
    write_text_atomic(out.license, "Synthetic data generated by tomgs (no real sensor data). "
                                        "Released under the MIT license of the tomgs project.\n")


def readme_text(seq: SimSequence, cfg: SimulateConfig) -> str:
    s = cfg.sim
    f = seq.figures
    depth_note = ("every frame" if cfg.depth_every == 1 else
                  f"every {cfg.depth_every}th frame (frames 0, {cfg.depth_every}, {2 * cfg.depth_every}, ...)")
    prior_file = "NNNNNN.npy (float32)" if cfg.prior_format == "npy" else "NNNNNN.png (uint16, disparity = png / scale)"
    cmd = cfg.command or (f"tomgs simulate OUT --scene {s.scene} --motion {s.motion} --frames {s.frames} "
                          f"--size {s.width}x{s.height} --seed {s.seed}" + (" --ffc" if s.ffc else "")
                          + (" --distortion" if s.distortion else "") + f" --prior-format {cfg.prior_format}"
                          + (f" --depth-every {cfg.depth_every}" if cfg.depth_every != 1 else "")
                          + (f" --netd-mk {s.sensor.netd_mk:g}" if abs(s.sensor.netd_mk - SensorConfig().netd_mk) > 0.05 else ""))
    dist_note = ("" if not any(seq.distortion) else
                 "\nThe frames, depth and prior were rendered *through* the radtan distortion of `calib.yaml`: "
                 "undistort depth and prior with the same maps as the frames (nearest-neighbour for depth) "
                 "before comparing them with undistorted workspace frames.")
    return f"""# Synthetic thermal sequence ({s.scene}, {s.motion} motion)

**Synthetic data**: rendered by `tomgs simulate` (ray-cast 3-D scene + microbolometer sensor model);
no real camera was involved. Made with:

```
{cmd}
```

- {s.frames} frames, {s.width}x{s.height}, {s.fps:g} Hz, seed {s.seed}; scene `{s.scene}`, motion `{s.motion}`;
  camera path {f.get('path_m')} m, depth {f.get('depth_min_m')} m (min) / {f.get('depth_median_m')} m (median).
- Raw counts p1..p99: {f.get('raw_p1')}..{f.get('raw_p99')} (14-bit, low contrast); fixed-pattern noise (column
  stripes, per-pixel gain/offset), vignetting, temporal noise (NETD {s.sensor.netd_mk:.0f} mK), slow offset drift.
- Frozen frames (FFC): {f.get('frozen_frames')} in {f.get('ffc_bursts')} bursts (see `ffc.txt`).

| File | Content |
|---|---|
| `thermal/NNNNNN.png` | raw 14-bit counts, uint16 PNG |
| `times.txt` | timestamp of each frame, seconds |
| `calib.yaml` | pinhole intrinsics + radtan k1 k2 p1 p2 (non-zero only when rendered through the lens) |
| `groundtruth.txt` | TUM `t tx ty tz qx qy qz qw`, camera-to-world (world z up, metres) |
| `depth/NNNNNN.npy` | float32 z-depth ground truth (m) of the rendered pixels, {depth_note} |
| `prior/{prior_file}` | simulated monocular prior: relative disparity, arbitrary per-frame scale and shift (`prior/meta.json`) |
| `ffc.txt` | flat-field-correction bursts: first and last frozen frame index per line |
| `sim.json` | every simulation parameter and key figures |

Conventions: camera x right, y down, z forward; z-depth (not ray length); pixel centres at integer
coordinates (OpenCV). A frozen frame repeats the previous image (and its prior), while its pose and
depth are the true ones at its timestamp.{dist_note}

Use: `tomgs ingest <this folder> WS` (or `tomgs run <this folder> WS`).
"""
