"""tlnet: Triangulation Learning Network (Qin, Wang, Lu, CVPR 2019) in PyTorch.

The package is laid out by what the data flows through:

``geometry`` (boxes, cameras, IoU) -> ``data`` (KITTI files, synthetic scenes)
-> ``model`` (backbone, anchors, RPN, refinement, coherence fusion)
-> ``training`` -> ``inference`` -> ``evaluation`` -> ``cli``.
"""

__version__ = "0.1.0"
