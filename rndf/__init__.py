"""rndf: the model core (robot descriptions, kinematics, networks, checkpoints).

Never imports grpc; the serving and training layers build on it.
"""

__version__ = "0.1.0"
