"""``python -m partgraph``: the ``partgraph`` command group (also what ``torchrun -m
partgraph ...`` runs)."""

from cli.main import cli

if __name__ == "__main__":
    cli(prog_name="partgraph")
