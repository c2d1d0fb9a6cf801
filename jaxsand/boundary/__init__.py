"""Box walls: mirror images (density and pressure), wall viscosity, wall friction."""
