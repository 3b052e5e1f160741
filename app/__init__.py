"""lisc.app: the command line, and (later) the web app, the 25 Hz scheduler and the scene."""
