"""The hierarchical graph VAE (StructureNet) over partgraph hierarchies."""
