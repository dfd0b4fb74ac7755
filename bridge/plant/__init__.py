"""The plant room: the FMU wrapper and the map of any plant FMU onto a scenario."""
