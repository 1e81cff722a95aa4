"""Robust body solving: optical markers straight to skeleton joints (Holden 2018, denoising)."""
