"""What a subject's display shows of their live run."""
from __future__ import annotations

__all__ = ["RunView", "VIEW_CODES"]

#: The ``view`` column of a sample: what the subject's display showed.
VIEW_CODES = {"top": 0, "chase": 1}


class RunView:
    """The subject's view of one run: their viewer key and client (None until their view
    connects), its scene, and the mode ("top" or "chase"). Who chooses the mode is the
    study's (``view`` in the config: "top", "chase" or "subject-choice")."""

    def __init__(self, config_view: str, key: str | None = None):
        self.choice = config_view == "subject-choice"
        self.mode = "chase" if config_view == "chase" else "top"
        self.key = key
        self.client = None
        self.direct = None   # the view's relay's direct path for its poses (app.view_frames)
        self.scene = None

    @property
    def code(self) -> int:
        return VIEW_CODES[self.mode]

    def switch(self, mode: str) -> bool:
        """The subject asks for ``mode``: True if it changed (only where they choose)."""
        if not self.choice or mode not in VIEW_CODES or mode == self.mode:
            return False
        self.mode = mode
        return True

    def draw(self, track, k: int, x) -> None:
        """Show sample ``k`` (state ``x``), building the scene for a new viewer client."""
        client = self.client
        if client is None:
            return
        if self.scene is None or self.scene.client is not client:
            from ..scene import SceneView
            self.scene = SceneView(client, track, view=self.mode, direct=self.direct)
        self.scene.view = self.mode
        self.scene.update(k, x)
