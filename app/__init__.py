"""lisc.app: the command line, the web app (FastAPI), the 25 Hz live runs, the viser scene
and its relay, and the pilot client that drives a running server."""
