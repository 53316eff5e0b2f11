"""The stages of the method: each reads its inputs from the archive, maps its kernels over the
painting with dask and stores its outputs; ``pipeline`` runs them in order."""
