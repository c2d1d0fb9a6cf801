"""SPH discretisation, no material: kernels, the neighbor list, pair sums, operators, tensor
algebra and the stable time step."""
