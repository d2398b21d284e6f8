"""Structure-preserving editing of box shapes and point clouds (``partgraph edit``).

``edits`` (selectors and box edits), ``tree`` (boxes of a fixed decoded tree as a
differentiable function of the code), ``optimise`` (the latent optimisation),
``report`` (what an edit achieved, and the files written), ``cloud`` (point clouds),
``runs`` (what the command loads). The public API is :mod:`partgraph_model.edit`.
"""
