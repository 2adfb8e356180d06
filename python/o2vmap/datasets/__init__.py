"""Dataset readers, writers and the built-in simulator; every format is read once, at the edge."""
