"""Perception: segment-everything masks, language embedders and relevancy."""
