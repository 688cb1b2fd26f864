"""Generated code for package rewind.api.v1 (`make proto` regenerates it)."""
