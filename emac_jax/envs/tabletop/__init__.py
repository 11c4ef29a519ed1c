"""MJX tabletop environments for the paper's three RT-1 domains (TAMP, pushing, manipulation)."""
