"""The site: the floor plan under the map (``plan``), named zones (``zones``) and each
robot's zone membership with hysteresis (``tracker``). All in the map (world) frame, metres.
No sockets, threads or event loops: the daemon's shells feed poses in and publish the events."""
