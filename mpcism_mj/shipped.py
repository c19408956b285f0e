"""The package's own registrations: importing this module registers the shipped
disturbance kinds, the shipped plants' default scenarios and the schemes.

The registry imports it on its first lookup (the ``mpcism_mj.plugins`` entry point
``shipped``, or by name from a source checkout); nothing imports it statically, so the
registry imports nothing of the package. Another package registers its own the same way:
an entry point in that group naming a module that registers on import (docs/api.md).
"""

import mpcism_mj.plant.disturbances
import mpcism_mj.plant.scenarios
import mpcism_mj.schemes  # noqa: F401  (its modules register the schemes)
