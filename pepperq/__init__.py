"""pepperq: sweet-pepper quantity and quality estimation from nightly greenhouse-row captures."""

__version__ = "0.1.0"
