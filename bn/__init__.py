"""bn package."""
