"""Warp kernels of warp-ao, one module per pipeline stage. Imports only warp and numpy."""
