"""Large Neighbourhood Search planners: the report's Algorithm 1 (``random_lns``), Algorithm 2
(``gar_lns``) and jaxlns's batched LNS with MIQP certification (``batched``)."""
