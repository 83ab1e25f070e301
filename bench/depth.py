"""Benchmark: frames/s of a Depth-Anything-V2-Small-sized model on CPU for 320x256 frames.

    python bench/depth.py [--frames 4] [--batch 2] [--threads 0]

The model has the real DA-V2-Small shape (DINOv2 ViT-S/14 backbone: hidden 384, 12 layers, 6 heads,
MLP 1536; DPT head: reassemble 384, neck 48/96/192/384, fusion 64) with **random** weights (timing
only), saved with ``save_pretrained`` and loaded through the same offline backend the stage uses.
Lines printed:

* ``model input``  -- the released processor settings (518 target, keep aspect ratio, multiple of
  14): a 320x256 frame becomes a 518x420 network input;
* ``native input`` -- ``--input-size 252``: about the working resolution (308x252);
* ``baseline``     -- everything except the network (3-channel replication, image processor,
  sampling back to 320x256): the per-frame overhead of the backend itself.

Times are medians of the batches after one warm-up batch. The CPU may be shared with other work:
treat the figures as indicative.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

W, H = 320, 256


def build_model(folder: Path) -> int:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    bb = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                      patch_size=14, image_size=518, out_indices=[3, 6, 9, 12], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=384, neck_hidden_sizes=[48, 96, 192, 384],
                              fusion_hidden_size=64, head_hidden_size=32, depth_estimation_type="relative")
    model = DepthAnythingForDepthEstimation(cfg).eval()
    model.save_pretrained(folder)
    DPTImageProcessor(do_resize=True, size={"height": 518, "width": 518}, keep_aspect_ratio=True,
                      ensure_multiple_of=14, resample=3, do_pad=False, image_mean=[0.485, 0.456, 0.406],
                      image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)
    return sum(p.numel() for p in model.parameters())


def frames(n: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(0)
    return np.stack([np.clip(80 + 100 * (xx + 5 * i) / W + 30 * np.sin(yy / 11) + rng.normal(0, 5, (H, W)), 0, 255)
                     for i in range(n)]).astype(np.uint8)


def time_batches(fn, data: np.ndarray, batch: int) -> float:
    """Frames/s: median seconds per frame over the batches after a warm-up batch."""
    fn(data[:batch])
    per_frame = []
    for s in range(0, len(data), batch):
        b = data[s:s + batch]
        t0 = time.perf_counter()
        fn(b)
        per_frame.append((time.perf_counter() - t0) / len(b))
    return 1.0 / statistics.median(per_frame)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from tomgs_formats.priors import read_hf_config
    from tomgs_recon.depth.base import LocalWeights, build_backend, gray_to_rgb
    from tomgs_recon.depth.hf import sample_to_frame

    data = frames(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        n_params = build_model(Path(tmp))
        print(f"DA-V2-Small-sized model (random weights): {n_params / 1e6:.1f} M parameters; "
              f"{args.frames} frames {W}x{H}, batch {args.batch}, torch {torch.__version__}, "
              f"{torch.get_num_threads()} threads")
        rows = []
        for label, size in (("model input", None), ("native input", 252)):
            weights = LocalWeights(Path(tmp), config=read_hf_config(Path(tmp)))
            be = build_backend("depth-anything-v2-small", weights, device="cpu", input_size=size)
            fps = time_batches(be.predict, data, args.batch)
            ih, iw = be.info.input_size
            rows.append((label, f"{iw}x{ih}", fps))
        proc = be.processor

        def overhead(b):
            pv = proc(images=list(gray_to_rgb(b)), return_tensors="pt", size={"height": 518, "width": 518})["pixel_values"]
            sample_to_frame(pv[:, 0], (0.0, 1.0, 0.0, 1.0), H, W)
        rows.append(("baseline (no network)", rows[0][1], time_batches(overhead, data, args.batch)))
    for label, inp, fps in rows:
        print(f"  {label:22s} net input {inp:8s} {fps:8.2f} frames/s  {1000 / fps:8.1f} ms/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
