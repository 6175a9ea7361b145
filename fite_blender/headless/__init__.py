"""Blender-side tools that the extension zip does not ship: headless batch scenes
(:mod:`.batch`), the cloth-simulated benchmark (:mod:`.synth`), the demo (:mod:`.demo`), the
extension builder (:mod:`.extension_cli`) and the ``fite`` command groups that need Blender
(:mod:`.commands`, the ``fite.commands`` entry point).

They import the extension by its absolute name (``fite_blender.addon``); the extension never
imports them. Importing this package does not import ``bpy``.
"""
