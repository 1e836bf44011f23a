"""Files to records: ``pipeline`` reads panoramas (in reader processes), reduces each to its probe
radiances and fits them in batches on this machine; ``ray`` runs the same on a Ray cluster
(``lightfit fit --engine ray``)."""
