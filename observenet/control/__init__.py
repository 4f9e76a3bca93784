"""Control: the constrained NMPC on the Ackermann model (paper, eq. 2)."""

from .nmpc import NMPC, NMPCConfig, NMPCLimits, NMPCResult, ackermann_rhs, ackermann_rk4

__all__ = ["NMPC", "NMPCConfig", "NMPCLimits", "NMPCResult", "ackermann_rhs", "ackermann_rk4"]
