"""Network shells over the rewind library: thin servicers, no method logic."""
