"""Shared test set-up: quiet, offline, deterministic thread behaviour."""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # before torch is imported (see tomgs_recon/__init__)
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
