"""The hierarchical graph VAE's networks: the model (:mod:`.model`), its encoder and
decoder layers, the matching of decoded to ground-truth children, the losses, and the
part point-cloud autoencoder (:mod:`.part_autoencoder`) whose encoder the ``pc`` part
geometry uses frozen."""
