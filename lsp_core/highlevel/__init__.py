"""High-level transfer learning with latent space priors (paper Section 3, App. C.4)."""
