"""cumuliform: large-scale animations of growing cumulus clouds by recursive mapping of a cloud primitive."""

__version__ = "0.1.0"
