"""Skinning fields in canonical space and the forward deformer they drive. See README.md in this
folder.
"""
