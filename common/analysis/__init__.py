"""Stability and transparency analyses (Llewellyn, small gain, transparency)."""
