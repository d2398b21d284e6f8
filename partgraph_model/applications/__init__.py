"""What a trained model is used for: decoding samples and reconstructions
(:mod:`.sample`), latent interpolation (:mod:`.interpolate`) and the evaluation protocol
(:mod:`.evaluate`)."""
