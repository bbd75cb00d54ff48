"""Model stages: backbone, anchors, coherence fusion (TLNet), heads, the detector glue."""

from .coherence import coherence_scores, fuse
from .detector import TLNet, make_input

__all__ = ["TLNet", "coherence_scores", "fuse", "make_input"]
