"""``mg view``: :mod:`.scene` loads what the page shows (a demo or an evaluation episode replayed, a run's keyframe
Gaussians; USD export) and :mod:`.page` serves it (viser) and drives headless Chromium for screenshots."""

# the package's modules (imported on use: they pull viser, Newton or torch)
__all__ = ["page", "scene"]
