"""The paper's Table 1 baselines from sgprep's own frozen features (`sgprep baseline`, docs/baselines.md):
an AnyLoc-style image database (VLAD over ``patch_tokens``) and an OpenMask3D-style object retrieval
(``object_embeddings``), ranked by ``sgprep evaluate``'s own retrieval. Torch-free.
"""
