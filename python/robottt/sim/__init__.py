"""MuJoCo bimanual YAM station (DESIGN.md §7)."""
