"""Scene graphs: one networkx graph per scan built from annotations (or SceneGraphFusion
predictions) with a vocabulary fixed by the training split, derived relations where none are
annotated, FPS point clouds per node, and the API to read them back.

``load_graph``, ``load_points``, ``graph_from_rows``, ``structure_edges`` and ``export`` are the
public API (:mod:`sgprep.graphs.io`); ``sgprep graphs`` runs :func:`sgprep.graphs.build.run`.
"""

from sgprep.graphs.io import export, graph_from_rows, load_graph, load_points, structure_edges

__all__ = ["export", "graph_from_rows", "load_graph", "load_points", "structure_edges"]
