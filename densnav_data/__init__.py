"""densnav_data: the formats every densnav stage reads and writes, and the CLI on top.

Format modules (``dataset``, ``artifact``, ``geometry``, ``errors``, ``provenance``) are used by
``sim``, ``estimation`` and ``synthesis``; ``cli`` and ``pipeline`` sit on top of all of them.
"""

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box

__all__ = ["Box", "DensnavError"]
__version__ = "0.1.0"
