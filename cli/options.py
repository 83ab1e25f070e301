"""Options that several commands take with one meaning, defined once (``tomgs ingest`` and
``tomgs run`` read the same inputs); defaults come from the stage configs."""
from __future__ import annotations

import typer

from tomgs_recon.stages.ingest import IngestConfig as _I

CALIB = typer.Option(None, "--calib", help="calibration YAML (plain, Kalibr camchain, ROS camera_info); "
                                           "default: one found in INPUT")
TOPIC = typer.Option(None, "--topic", help="bag image topic")
RESIZE = typer.Option(_I.resize, "--resize", help="working resolution: auto (320x256, or the largest size within it of the input's aspect ratio) | WxH | native")
FPS = typer.Option(None, "--fps", help="frame rate when the input carries no timestamps (default: a nominal "
                                       "30 Hz, with a warning)")
FRAMES = typer.Option(None, "--frames", help="A:B: only input frames A (inclusive) to B (exclusive); either side "
                                             "may be left out")
STRIDE = typer.Option(_I.stride, "--stride", help="keep every N-th input frame")
FOV_DEG = typer.Option(_I.fov_deg, "--fov-deg", help="no calibration file: horizontal field-of-view guess, the "
                                                     "self-calibration's start and its fallback")
