"""The study's protocol: what a subject goes through, in which order, under which label.

========================  ==============================================================
:mod:`.config`            the study file (TOML): durations, conditions, courses, input, view
:mod:`.hypotheses`        its test families and the reasons for its equivalence bounds
:mod:`.texts`             what a subject reads: items, page texts, nothing naming a condition
:mod:`.fields`            the readers of a field (each error names the field)
:mod:`.steps`             the steps of a subject and the persisted state machine over them
:mod:`.runs`              a run's life: statuses, phases, the rule and record of its end
:mod:`.allocation`        counterbalancing: permuted blocks over the Latin-square orders
:mod:`.latin_square`      the Williams design
:mod:`.blinding`          the neutral labels
:mod:`.designs`           the controller set a study drives (design files)
:mod:`.service`           creating a study and enrolling a subject
:mod:`.files`             reading the documents a study is made from
========================  ==============================================================
"""
