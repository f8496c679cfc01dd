"""Contraction certificates and the rewards shaped by them."""
