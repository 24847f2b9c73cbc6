"""The QPU gateway: packs quantum-head circuits of many actors onto a chip and answers them."""
