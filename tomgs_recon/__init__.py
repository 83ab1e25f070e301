"""tomgs_recon: the algorithms of tomgs (functional cores) and the thin stage runners.

Sub-packages: ``enhance`` (16->8 bit), ``depth`` (monocular priors), ``geometry`` (camera, Lie
groups, alignment), ``tracking`` (TIO odometry), ``mapping`` (proxy depth + Gaussian splatting),
``evaluation`` (ATE, image metrics), ``mesh`` (TSDF / Poisson), ``simulate`` (synthetic thermal
sequences) and ``stages`` (one runner per CLI stage). Conventions: see
:mod:`tomgs_recon.geometry.camera`.
"""
__version__ = "0.1.0"
