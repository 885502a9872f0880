"""Reading and writing the files md_classic consumes and produces.

Feature videos (.npy/.npz/.safetensors/.pt), meshes, and atomic output helpers. Nothing here
imports torch: torch files are read with a restricted unpickler that builds numpy arrays.
"""
