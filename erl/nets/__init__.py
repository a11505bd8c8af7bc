"""The networks: the Gaussian policy over MP weights and its sampler (:mod:`.policy`), the value
networks (:mod:`.value`) and the running normalisation both use (:mod:`.normalization`)."""
