"""Shared pytest fixtures: each area keeps its fixtures in its own tests/fixtures_*.py module,
imported here so that every test module sees them."""
from fixtures_vcan import *  # noqa
from fixtures_bridge import *  # noqa
from fixtures_fmu import *  # noqa
from fixtures_browser import *  # noqa


#: Test files that take minutes of one core without waiting on anything else (the QEMU VM under
#: TCG): collected first, so that under ``-n 2 --dist loadfile`` one worker starts them while the
#: other runs everything else.
LONG_FIRST = ("test_vcan_in_vm.py",)


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.path.name not in LONG_FIRST)  # stable: the rest keep order
