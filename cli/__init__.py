"""Command-line interface: thin click commands over the partgraph library."""
