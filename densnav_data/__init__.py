"""densnav_data: the formats every densnav stage reads and writes.

Trajectory datasets, artifacts (models, controllers), errors, geometry, provenance and the
importers of users' logs. It imports none of the other densnav packages (``docs/architecture.md``).
"""

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box

__all__ = ["Box", "DensnavError"]
