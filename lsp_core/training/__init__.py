"""Training, evaluation and pictures of the demonstration models: the VAE and the latent space priors
(paper Section 2.2, App. C.1, C.2). ``lsp train vae|prior``, ``lsp encode`` and ``lsp eval vae|prior`` wrap these."""
