"""The physics, one module or package per thesis section: water (3.1–3.2), sand (3.3), the
sand–water coupling and the time integration. Each holds its pair formulas and its stage."""
