"""The offline learning side: keynode data sets, subgraphs, P-GAT training, place-recognition evaluation
(recall, protocols, the live detector's threshold), simulated keynode sessions, BEV data and encoder training.

It builds on the live stages (``pgat_slam.place.model``, ``pgat_slam.place.descriptors``, ``pgat_slam.place.pgat_detector``, ...);
the live stages never import it.
"""
