"""swarmlink: decentralized connectivity control of robot swarms over real, lossy radios."""

__version__ = "0.1.0"
