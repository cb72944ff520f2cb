"""Place recognition: global descriptors and their encoders (``descriptors``, ``bev_encoders``), the loop detectors
and their registry (``detectors``, ``pgat_detector``) and the P-GAT network with its checkpoints (``model``)."""
