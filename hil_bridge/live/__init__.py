"""The live view: a node's tap (:mod:`.tap`), the page's server (:mod:`.server`) and the page.

Between the analysis and the run layers: the run's nodes import the tap; the server reads taps and
finished runs' records, and never runs a loop.
"""
