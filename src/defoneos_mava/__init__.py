"""defoneos-mava: a JAX-native, vectorised multi-agent RL curriculum for quadrotor swarms."""

__version__ = "0.1.0"
