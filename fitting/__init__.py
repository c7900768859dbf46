"""fitting: recover materials from images with optimistix."""
