"""Training side: torch loaders over the shards (:mod:`.data`), the built-in patch and view
descriptors (:mod:`.features`, torch-free), and ``sgprep train-minimal``'s small SceneGraphLoc-style
model (:mod:`.model`), loss (:mod:`.loss`), room-retrieval evaluation (:mod:`.evaluate`) and loop
(:mod:`.trainer`). Only the torch modules need ``pip install sgprep[train]``.
"""
