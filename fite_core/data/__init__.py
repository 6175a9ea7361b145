"""Training data: the subject folder, occupancy samples, garments, synthetic subjects. See
README.md in this folder.
"""
