"""Studies with real people: answers in a browser or a terminal, stored so that none is lost.

A study folder holds a SQLite database (the configuration, participants, every query handed
out and every answer) and the clips. ``torchpref study create|add-participant|serve|status|
revoke|export|terminal`` drive it; :class:`Study` is the same from Python.
"""

from .config import StudyConfig
from .store import SCHEMA_VERSION, Store
from .study import Study, pool_identity

__all__ = ["SCHEMA_VERSION", "Store", "Study", "StudyConfig", "pool_identity"]
