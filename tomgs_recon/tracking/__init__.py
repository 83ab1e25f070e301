"""tomgs_recon.tracking: the TIO tracker (``track_sequence``, ``TrackerConfig``, ``TrackResult``
from :mod:`.tio`) and its update operators (:mod:`.operator`)."""

_EXPORTS = {"track_sequence", "TrackerConfig", "TrackResult"}


def __getattr__(name):  # lazy: importing the package stays cheap
    if name in _EXPORTS:
        from tomgs_recon.tracking import tio
        return getattr(tio, name)
    raise AttributeError(f"module 'tomgs_recon.tracking' has no attribute {name!r}")
