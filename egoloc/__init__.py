"""egoloc: where did I last see this object? 3D localisation of visual queries in egocentric video.

The package logs through ``logging.getLogger("egoloc")`` and never prints; the command-line
entry points (``egoloc``, ``train.py``, ``infer.py``) configure logging and print results.
"""

from egoloc.errors import EgolocError, InputError

__version__ = "0.1.0"
__all__ = ["EgolocError", "InputError", "__version__"]
