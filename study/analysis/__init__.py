"""The analysis of a study: its tables, the hypothesis tests, the mixed model, planning.

========================  ==============================================================
:mod:`.analyze`           the declared tests on the complete subjects (:func:`analyze`)
:mod:`.statistics`        paired t-tests, TOST, Bonferroni–Holm, power (scipy.stats)
:mod:`.mixed_model`       the supplementary mixed model over the runs (statsmodels)
:mod:`.tables`            the runs as one pandas table
:mod:`.planning`          sample size and the preregistration's derivation
========================  ==============================================================
"""
