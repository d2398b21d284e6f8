"""Runs: the run-folder layer (:mod:`.folder`), checkpoints of the VAE
(:mod:`.checkpoint`), the device choice (:mod:`.device`), the VAE's training loop
(:mod:`.train`) and the part autoencoder's pre-training (:mod:`.pretrain_parts`)."""
