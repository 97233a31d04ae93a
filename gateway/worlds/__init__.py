"""Simulated and recorded worlds: robots' motion and sightings as estimator events
(``sim``, ``arena``, the MRCLAM data set), the packets their firmware would send (``robots``),
worlds of packets with ground truth (``world``), and radio silences (``silence``). Used by the
fake coordinator and by the offline tools; imports neither."""
