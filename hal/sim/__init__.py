"""hal/sim package."""
