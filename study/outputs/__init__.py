"""What a study hands out: the HTML report (:mod:`.report`, :mod:`.plots`, Jinja2 templates
in ``templates/``) and the CSV bundle (:mod:`.export`)."""
