"""Control: the constrained NMPC on the Ackermann model (paper, eq. 2)."""

from .nmpc import NMPC, NMPCConfig, NMPCResult

__all__ = ["NMPC", "NMPCConfig", "NMPCResult"]
