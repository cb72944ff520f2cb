"""Multi-session SLAM: maps of earlier sessions (``map_file``: save, load, refuse a mismatch, merge) and a new
session relocalised in one, with the joint graph of the two (``localiser``)."""
