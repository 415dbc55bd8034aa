"""GUI dataset loaders: pure functions from source files to unified `Trajectory` iterators."""

from navimaster_jax.data.loaders.android_control import load_android_control
from navimaster_jax.data.loaders.common import LoaderError, LoadStats, content_direction_from_finger
from navimaster_jax.data.loaders.gui_odyssey import load_gui_odyssey

__all__ = [
    "LoadStats",
    "LoaderError",
    "content_direction_from_finger",
    "load_android_control",
    "load_gui_odyssey",
]
