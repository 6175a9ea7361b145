"""FITE for Blender: the extension (:mod:`fite_blender.addon`, what the extension zip ships)
and the Blender-side tools that are not shipped (:mod:`fite_blender.headless`: batch scenes,
the cloth-simulated benchmark, the demo, the extension builder and the ``fite`` command
groups that need Blender).

Importing this package imports neither ``bpy`` nor ``fite_core``.
"""
