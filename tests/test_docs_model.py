"""The docs say what the code does (issue 30 §3): train-minimal's --modalities default, the packed
file names, the CPU-only torch line beside every `sgprep[features]`/`[train]` install, the loader
reading patch_tokens, the objects of object_embeddings against the nodes, ScanNet's feature
storage, and the mapping onto SceneGraphLoc's own files. Each check names what it read, and the
control: a text that says otherwise fails it."""

import inspect
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CPU = "pip install torch --index-url https://download.pytorch.org/whl/cpu"


def _readme_modalities(text: str) -> str:
    return re.search(r"sgprep train-minimal [^|]*--modalities (\w+)", text)[1]


def test_readme_gives_the_modalities_default_of_the_code():
    from sgprep.cli.training import train_minimal

    default = inspect.signature(train_minimal).parameters["modalities"].default.default
    assert _readme_modalities((REPO / "README.md").read_text()) == default
    assert _readme_modalities("| `sgprep train-minimal [--modalities PASR]` |") != default  # the control


def test_readme_names_packed_files_as_pack_writes_them():
    from sgprep.store import layout

    written = re.search(r"``(packed-[^`]+)``", inspect.getsource(layout))[1]  # the module's own docstring
    assert f"`{written}`" in (REPO / "README.md").read_text(), written


def _installs_without_cpu_line(text: str) -> list[str]:
    """Lines installing sgprep[train] or [features] (or ".[…train…]") with no CPU-only torch line
    within 6 lines."""
    lines = text.splitlines()
    return [line for k, line in enumerate(lines) if re.search(r"pip install [^\n]*(sgprep|\.)\[[^\]]*(train|features)", line)
            and not any(CPU in near for near in lines[max(0, k - 6):k + 7])]


@pytest.mark.parametrize("doc", ["README.md", "docs/data.md", "docs/baselines.md", "docs/features.md"])
def test_every_torch_extra_install_has_the_cpu_line_beside_it(doc):
    assert _installs_without_cpu_line((REPO / doc).read_text()) == []
    assert _installs_without_cpu_line("pip install 'sgprep[features]'") != []  # the control


def test_the_install_hint_of_a_missing_torch_gives_the_cpu_line():
    from sgprep.errors import install_hint

    assert install_hint("train").startswith(CPU) and install_hint("features").startswith(CPU)
    assert CPU not in install_hint("viz")  # no torch there


def test_data_md_says_what_the_loader_and_the_feature_tables_do():
    text = " ".join((REPO / "docs" / "data.md").read_text().split())
    assert "`OUT/<dataset>/patch_tokens` is read directly" in text
    source = (REPO / "sgprep" / "train" / "data.py").read_text()  # read, not imported: it needs torch
    assert '"tokens" if "tokens" in table.column_names' in source  # ...as the code does
    assert "2.36 MB per frame" in text and "5.9 TB" in text and "frame_step" in text
    assert round(24 * 32 * 1536 * 2 / 1e6, 2) == 2.36  # the arithmetic: ScanNet's grid at ViT-g, float16
    assert "`object_embeddings` and `nodes` cover different objects" in text
    assert "has an embedding and no node" in " ".join((REPO / "docs" / "baselines.md").read_text().split()) or \
        "is in this map and has no node" in " ".join((REPO / "docs" / "baselines.md").read_text().split())


def test_vlsg_mapping_names_each_file_its_dataloader_reads():
    text = (REPO / "docs" / "vlsg.md").read_text()
    for original in ("patch_anno/patch_anno_16_9", "Features2D/DinoV2_16_9_scan", "obj_dinov2_top10_l3",
                     "files/orig/data", "obj_visual_emb", "obj_image_votes_topK", "bow_vec_object_attr_feats",
                     "bow_vec_object_edge_feats", "rel_trans", "obj_points", "objects_id",
                     "src/datasets/scan3r_objpair_XTAE_SGI.py"):
        assert original in text, original
    from sgprep.store.schemas import feature_schemas, graph_schemas, project_schemas

    columns = {f.name for s in [*project_schemas(True, 144, 3).values(), *feature_schemas(144, 384, 3, "float16", True).values(),
                                *graph_schemas([64], True, {"predicates": ["a"], "attributes": ["b"]}).values()] for f in s}
    named = set(re.findall(r"`(?:\w+\.)?(\w+)`", text))
    assert {"tokens", "labels", "labels_reference", "attr_bow", "rel_bow", "rel_translation", "node_id",
            "embeddings", "frame_idx"} <= named & columns
