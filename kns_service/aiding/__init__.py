"""Aiding measurement models: each turns one source's data and the INS solution into
``(innovation, H, R)`` for the error-state filter. Pure: no I/O, no clock."""
