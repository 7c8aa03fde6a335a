"""Small helpers shared by every layer (nothing here imports another darhp package)."""
