"""Studies in silico: virtual subjects (:mod:`.virtual_subject`) and the pilot that drives
them through the real protocol and store (:mod:`.pilot`)."""
