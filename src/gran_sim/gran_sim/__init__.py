"""2D MLS-MPM simulator of sand in a rigid open box (NGF and Drucker-Prager), dataset generator and simulator node."""
