"""Readers and writers: PartNet raw shape folders, the StructureNet dataset format."""
