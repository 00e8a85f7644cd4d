"""See miucb_world/__init__.py: imported first, so that numpy loads with the shared numerics."""

import miucb_world  # noqa: F401
