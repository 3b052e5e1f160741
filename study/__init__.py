"""lisc.study: protocol, counterbalancing, blinding, virtual subjects, storage, statistics."""
