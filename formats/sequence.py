"""Layout of a sequence folder: what ``tomgs simulate`` writes and ``tomgs ingest`` / ``tomgs run``
read back (the VIVID-style ``thermal/`` folder plus ground truth)::

    OUT/thermal/NNNNNN.png       raw frames (16-bit)
    OUT/times.txt                one timestamp [s] per frame
    OUT/calib.yaml               calibration (intrinsics + distortion)
    OUT/groundtruth.txt          TUM trajectory, camera-to-world
    OUT/depth/NNNNNN.npy         ground-truth z-depth (every k-th frame)
    OUT/prior/NNNNNN.npy|png     monocular prior + meta.json (``tomgs depth --model external``)
    OUT/temperature/NNNNNN.npy   ground-truth temperature [K] (optional)
    OUT/ffc.txt                  flat-field correction bursts
    OUT/sim.json                 the simulation's parameters and figures (``tomgs_formats.outputs`` marker)
    OUT/README.md, OUT/LICENSE
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tomgs_formats.workspace import frame_stem

SIM_MARKER = "sim.json"


@dataclass(frozen=True)
class SequenceFolder:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def thermal(self, index: int) -> Path:
        return self.root / "thermal" / f"{frame_stem(index)}.png"

    def temperature(self, index: int) -> Path:
        return self.root / "temperature" / f"{frame_stem(index)}.npy"

    def depth(self, index: int) -> Path:
        return self.root / "depth" / f"{frame_stem(index)}.npy"

    @property
    def prior_dir(self) -> Path:
        return self.root / "prior"

    def prior(self, index: int, suffix: str = ".npy") -> Path:
        return self.prior_dir / f"{frame_stem(index)}{suffix}"

    @property
    def times_txt(self) -> Path:
        return self.root / "times.txt"

    @property
    def calib_yaml(self) -> Path:
        return self.root / "calib.yaml"

    @property
    def groundtruth_txt(self) -> Path:
        return self.root / "groundtruth.txt"

    @property
    def ffc_txt(self) -> Path:
        return self.root / "ffc.txt"

    @property
    def readme_md(self) -> Path:
        return self.root / "README.md"

    @property
    def license(self) -> Path:
        return self.root / "LICENSE"
