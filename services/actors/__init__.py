"""Actor processes: low-level (V-MPO unrolls on the tracking task) and high-level (SAC transitions on transfer tasks)."""
