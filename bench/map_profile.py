"""Where mapping time goes: a timer around each part of one mapping run (``bench/map.py --profile``).

    python bench/map_profile.py WS [--set FIELD=VALUE ...]     # profile `tomgs map WS` (a copy)

Parts: projection (forward / backward), binning (depth sort + tile counting sort), gathering the
per-tile entries, compositing forward / backward, the reduction of per-entry gradients, the loss
(eq. (11) and SSIM, forward), the autograd engine's own work outside the custom kernels, the
optimiser step, densification and pruning, view selection and keyframe tests (renders without
gradient for the keyframe test, visible sets, spawning), and the rest (Python overhead, data
preparation, checkpoints). Each part is timed in CPU seconds of the whole process
(``time.process_time``: the numba kernels' threads included) and in wall seconds, exclusive of
the parts nested in them (compositing runs inside the autograd backward and inside the keyframe
test's renders: each second is counted once, in the innermost part). The timers wrap module
attributes, so nothing in the mapper is changed by profiling.
"""
from __future__ import annotations

import time
from contextlib import contextmanager

_PARTS = [  # (label, module, attribute)
    ("autograd backward (torch ops)", "torch.autograd", "backward"),
    ("projection fwd", "tomgs_recon.mapping.raster_cpu_project", "project_forward"),
    ("projection bwd", "tomgs_recon.mapping.raster_cpu_project", "project_backward"),
    ("binning", "tomgs_recon.mapping.raster_cpu_kernels", "bin_gaussians"),
    ("gathering", "tomgs_recon.mapping.raster_cpu_kernels", "gather_entries"),
    ("compositing fwd", "tomgs_recon.mapping.raster_cpu_kernels", "forward_tiles"),
    ("compositing bwd", "tomgs_recon.mapping.raster_cpu_kernels", "backward_tiles"),
    ("gradient reduction", "tomgs_recon.mapping.raster_cpu_kernels", "reduce_entries"),
    ("rasterizer wrapper (sort, conversions)", "tomgs_recon.mapping.mapper", "rasterize"),
    ("loss fwd (eq. 11 + SSIM)", "tomgs_recon.mapping.mapper", "mapping_loss"),
    ("optimiser step", "torch.optim.adam", "adam"),
    ("densify / prune", "tomgs_recon.mapping.strategy", "AbsGSStrategy.densify_and_prune"),
    ("keyframe test / spawn / visibility", "tomgs_recon.mapping.mapper", "Mapper.process_candidate"),
    ("end-of-keyframe visibility / prune", "tomgs_recon.mapping.mapper", "Mapper.end_of_keyframe"),
    ("mapper setup (coarse pyramid, extent)", "tomgs_recon.mapping.mapper", "Mapper.__init__"),
]


def set_field(cfg, kv: str) -> None:
    """``a.b=value`` on a (nested) dataclass, the value parsed as the field's current type."""
    key, val = kv.split("=", 1)
    *path, last = key.split(".")
    obj = cfg
    for part in path:
        obj = getattr(obj, part)
    typ = type(getattr(obj, last))
    setattr(obj, last, (val.lower() in ("1", "true", "yes")) if typ is bool else typ(val))


class Profile:
    """Accumulated CPU and wall seconds per part, with the call counts."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}
        self.wall: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.total_cpu = 0.0
        self.total_wall = 0.0

    def add(self, label: str, cpu: float, wall: float) -> None:
        self.cpu[label] = self.cpu.get(label, 0.0) + cpu
        self.wall[label] = self.wall.get(label, 0.0) + wall
        self.calls[label] = self.calls.get(label, 0) + 1

    def table(self) -> list[tuple[str, int, float, float, float]]:
        """Rows (label, calls, cpu s, wall s, % of cpu), exclusive of nested parts."""
        cpu, wall = self.cpu, self.wall
        rest_cpu = self.total_cpu - sum(cpu.values())
        rest_wall = self.total_wall - sum(wall.values())
        rows = [(k, self.calls[k], cpu[k], wall[k], 100 * cpu[k] / max(self.total_cpu, 1e-9)) for k in cpu]
        rows.sort(key=lambda r: -r[2])
        rows.append(("other (Python, data, checkpoints)", 0, rest_cpu, rest_wall,
                     100 * rest_cpu / max(self.total_cpu, 1e-9)))
        return rows

    def print(self, title: str) -> None:
        print(f"\nprofile: {title}: {self.total_cpu:.1f} s CPU, {self.total_wall:.1f} s wall")
        print(f"  {'part':40s} {'calls':>7s} {'CPU s':>8s} {'wall s':>8s} {'% CPU':>6s}")
        for label, n, c, w, p in self.table():
            print(f"  {label:40s} {n:7d} {c:8.2f} {w:8.2f} {p:6.1f}")


def _resolve(modname: str, attr: str):
    import importlib

    obj = importlib.import_module(modname)
    *path, last = attr.split(".")
    for p in path:
        obj = getattr(obj, p)
    return obj, last


@contextmanager
def profiled():
    """Context manager: wraps the parts' functions, yields a :class:`Profile`, restores them."""
    prof = Profile()
    saved = []
    stack: list[list[float]] = []   # per open call: [CPU, wall] spent in nested timed calls

    for label, modname, attr in _PARTS:
        owner, name = _resolve(modname, attr)
        fn = getattr(owner, name)

        def timed(*args, __fn=fn, __label=label, **kw):
            c0, w0 = time.process_time(), time.perf_counter()
            stack.append([0.0, 0.0])
            try:
                return __fn(*args, **kw)
            finally:
                inner = stack.pop()
                dc, dw = time.process_time() - c0, time.perf_counter() - w0
                prof.add(__label, dc - inner[0], dw - inner[1])
                if stack:
                    stack[-1][0] += dc
                    stack[-1][1] += dw

        saved.append((owner, name, fn))
        setattr(owner, name, timed)
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        yield prof
    finally:
        prof.total_cpu = time.process_time() - c0
        prof.total_wall = time.perf_counter() - w0
        for owner, name, fn in reversed(saved):
            setattr(owner, name, fn)


def main() -> None:
    import argparse
    import shutil
    import tempfile
    from pathlib import Path

    import cv2  # noqa: F401  (before pycolmap-linked modules)

    from tomgs_formats.workspace import Workspace
    from tomgs_recon.stages.map import MapStageConfig, run

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ws", type=Path, help="a workspace with a finished track stage (copied, never changed)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a MapConfig field, as bench/map.py --set")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        shutil.copytree(a.ws, ws, ignore=shutil.ignore_patterns("map", "renders", "eval", "export", "mesh"))
        cfg = MapStageConfig(progress=False)
        for kv in a.set:
            set_field(cfg.mapper, kv)
        with profiled() as prof:
            res = run(Workspace(ws), cfg, force=True)
        prof.print(f"tomgs map {a.ws} {' '.join(a.set)}")
        f = res.figures if hasattr(res, "figures") else {}
        print(f"  figures: gaussians {f.get('gaussians')}, iterations {f.get('iterations')}, "
              f"map_seconds {f.get('map_seconds')}")


if __name__ == "__main__":
    main()
