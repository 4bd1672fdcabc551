"""freqfm_jax: frequency-conditioned Flow Matching (FreqFM) action experts in pure JAX."""
