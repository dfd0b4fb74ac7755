"""Shared pytest fixtures: each area keeps its fixtures in its own tests/fixtures_*.py module,
imported here so that every test module sees them."""
from fixtures_vcan import *  # noqa
from fixtures_bridge import *  # noqa
from fixtures_fmu import *  # noqa
from fixtures_browser import *  # noqa
