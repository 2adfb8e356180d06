"""Plain numpy references of the Rust core's fast paths, one module per operation.

They are deliberately simple (vectorised numpy, no Python loops over pixels, rays or points; sorting and
``searchsorted`` stand in for hash maps). Tests compare the extension against them, and ``o2vmap bench core`` times
both on the same data after checking that they agree.
"""
