"""The ZigBee network zigloc owns: its settings (key, PAN ids, channel), the open coordinator
backup format, the files in the state directory, robot bindings and the network map. No
sockets, serial ports or event loops here; the radio and the daemon do the I/O."""
