"""USD I/O: the only modules of warp-ao that import pxr."""
