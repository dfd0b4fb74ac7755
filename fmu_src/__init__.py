"""Plant models in C, packaged as FMI 2.0 / 3.0 co-simulation FMUs, and their build."""
