"""Files to records: ``pipeline`` reads panoramas (in reader processes), reduces each to its probe
radiances and fits them in batches on this machine; ``residual`` is its residual mode
(``lightfit fit --residual DIR``: each panorama split in its reader, the residual written
there); ``ray`` runs the paper's mode on a Ray cluster (``lightfit fit --engine ray``)."""
