"""FITE: learning implicit templates for point-based clothed human modeling.

The method as a library with no Blender dependency. See README.md in this folder.
"""

from fite_core.errors import FiteError

__all__ = ["FiteError"]
__version__ = "0.1.0"
