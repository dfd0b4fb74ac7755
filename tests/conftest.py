"""Shared pytest fixtures: each area keeps its fixtures in its own tests/fixtures_*.py module,
imported here so that every test module sees them."""
