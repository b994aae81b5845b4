"""Beam transforms and the pure functions they call: the data logic of RT-Cache."""
