"""`tomgs simulate` command."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

from tomgs_cli.common import cli_errors, print_result
from tomgs_recon.stages.simulate import SimConfig, SimulateConfig

_SIM = SimConfig()


def parse_size(text: str) -> tuple[int, int]:
    """'640x512' -> (640, 512)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size {text!r}: expected WxH, e.g. 320x256") from None
    return w, h


@cli_errors
def command(
    out: Path = typer.Argument(..., help="output sequence folder (created; replaced if it is an older simulation)"),
    scene: str = typer.Option(_SIM.scene, "--scene", help="room | corridor | office"),
    motion: str = typer.Option(_SIM.motion, "--motion", help="smooth | aggressive (fast pans and shake) | pan (yaw "
                               "~100 deg/s, bursts to 300) | drive (corridor, 6 m/s forward) | revisit (out and back) | "
                               "loop (a closed lap every 24 s, repeated: long sequences)"),
    frames: int = typer.Option(_SIM.frames, "--frames", help="number of frames"),
    size: str = typer.Option(f"{_SIM.width}x{_SIM.height}", "--size", help="image size WxH"),
    fps: float = typer.Option(_SIM.fps, "--fps", help="frame rate (Hz)"),
    seed: int = typer.Option(_SIM.seed, "--seed", help="random seed (output is bit-identical per seed)"),
    ffc: bool = typer.Option(False, "--ffc", help="flat-field corrections: bursts of frozen frames (ffc.txt)"),
    distortion: bool = typer.Option(False, "--distortion", help="render through radtan lens distortion"),
    moving_object: bool = typer.Option(False, "--moving-object", help="a warm box crossing the view on its own path"),
    blank: str = typer.Option(None, "--blank", help="A:N: frames A..A+N-1 see a covered lens (uniform scene)",
                              show_default=False),
    netd_mk: float = typer.Option(None, "--netd-mk", help="sensor temporal noise as NETD in mK (the default is a FLIR "
                                  "Boson-class core; 0 = noise-free)", show_default=f"{_SIM.sensor.netd_mk:.0f}"),
    prior_format: str = typer.Option(SimulateConfig.prior_format, "--prior-format", help="npy (float32) | png16 (uint16, value = png / scale)"),
    depth_every: int = typer.Option(SimulateConfig.depth_every, "--depth-every", help="write GT depth for every k-th frame only"),
    depth_preview: bool = typer.Option(False, "--depth-preview", help="colour PNG preview beside each depth map"),
    temperature: bool = typer.Option(False, "--temperature", help="also write per-pixel ground-truth temperature "
                                     "(temperature/NNNNNN.npy, kelvin)"),
    force: bool = typer.Option(False, "--force", help="redo even if OUT holds a simulation with the same settings"),
) -> None:
    """Render a synthetic raw thermal sequence (14-bit frames, GT poses and depth, calibration, prior)."""
    from tomgs_recon.stages.simulate import run

    w, h = parse_size(size)
    sim = SimConfig(scene=scene, motion=motion, frames=frames, width=w, height=h, fps=fps, seed=seed,
                    ffc=ffc, distortion=distortion, moving_object=moving_object)
    if blank:
        try:
            a, n = (int(v) for v in blank.split(":"))
        except ValueError:
            raise ValueError(f"--blank {blank!r}: expected FIRST:COUNT, e.g. 100:12") from None
        sim.blank = (a, n)
    if netd_mk is not None:
        sim.sensor = sim.sensor.with_netd(netd_mk)
    argv = sys.argv[1:]
    cmdline = "tomgs " + " ".join(shlex.quote(a) for a in argv) if argv[:1] == ["simulate"] else ""
    cfg = SimulateConfig(sim=sim, prior_format=prior_format, depth_every=depth_every,
                         depth_preview=depth_preview, temperature=temperature, command=cmdline)
    print_result(run(out, cfg, force=force))
