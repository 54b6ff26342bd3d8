"""The sfmcal application: images and files in, reconstructions and reports out.

Stages talk through plain data and through the cache in the output folder; ``pipeline``
imports ``sfmcal``, never the other way round.
"""
