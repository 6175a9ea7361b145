"""Stage two: the point avatar (paper 3.2), its training and inference. See README.md in this
folder.
"""
