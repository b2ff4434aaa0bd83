import json

import pytest

from stereopatch.core.config import PRESETS, FusionConfig, PolicyConfig, from_dict, get_preset, to_dict


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = get_preset(name)
    again = from_dict(PolicyConfig, json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg


def test_paper_preset_is_the_papers_geometry():
    p = get_preset("paper").perception
    assert p.grid == (20, 40) and p.image_size == (320, 640)
    assert (p.rgb.kind, p.rgb.patch) == ("dinov3", 16) and (p.depth.kind, p.depth.patch) == ("defm", 14)
    # each branch's input size yields the same lattice: 640x320 / 16 and 560x280 / 14
    assert (640 // 16, 320 // 16) == (560 // 14, 280 // 14) == (p.grid[1], p.grid[0])


def test_bad_configs_are_named():
    with pytest.raises(KeyError, match="known presets"):
        get_preset("nope")
    d = to_dict(get_preset("compact"))
    d["perception"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        from_dict(PolicyConfig, d)
    d = to_dict(get_preset("compact"))
    d["perception"]["variant"] = "magic"
    with pytest.raises(ValueError, match="magic"):
        from_dict(PolicyConfig, d)


def test_every_way_of_building_a_config_is_validated():
    import dataclasses

    import numpy as np

    from stereopatch.core.config import ACTConfig, DPConfig, EncoderConfig, PerceptionConfig, WristConfig

    ConfigError = ValueError  # stereopatch.core.config.ConfigError, a ValueError (checked below)

    with pytest.raises(ConfigError, match=r"^ACTConfig\.d_model: expected an integer, got '128' \(a string\)$"):
        ACTConfig(d_model="128")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"ACTConfig\.d_model: 30 is not divisible by nheads=4"):
        dataclasses.replace(ACTConfig(), d_model=30)
    with pytest.raises(ConfigError, match=r"DPConfig\.ema_decay: must be finite, got inf"):
        DPConfig(ema_decay=float("inf"))
    with pytest.raises(ConfigError, match=r"DPConfig\.inference_steps: must be <= 100, got 101"):
        DPConfig(inference_steps=101)
    with pytest.raises(ConfigError, match=r"DPConfig\.clip_sample: expected true or false, got 1"):
        DPConfig(clip_sample=1)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"WristConfig\.tokens: must be a perfect square"):
        WristConfig(tokens=3)
    with pytest.raises(ConfigError, match=r"EncoderConfig\.depth_scale: must be > 0, got -0\.05"):
        EncoderConfig(depth_scale=-0.05)
    with pytest.raises(ConfigError, match=r"PerceptionConfig\.grid\[1\]: must be >= 1, got 0"):
        PerceptionConfig(grid=(10, 0))
    with pytest.raises(ConfigError, match=r"PerceptionConfig\.depth\.kind: 'compact_rgb' is not a depth encoder"):
        PerceptionConfig(depth=EncoderConfig(kind="compact_rgb"))
    with pytest.raises(ConfigError, match=r"PolicyConfig\.n_action_steps: must be <= 10, got 11"):
        dataclasses.replace(get_preset("compact"), n_action_steps=11)
    # lists become tuples and numpy scalars plain numbers, so configs stay hashable and JSON-ready
    p = PerceptionConfig(grid=[np.int64(10), 20], image_size=[160, 320])  # type: ignore[arg-type]
    assert p.grid == (10, 20) and type(p.grid[0]) is int and hash(p) == hash(PerceptionConfig())
    assert type(EncoderConfig(depth_scale=1).depth_scale) is float
    from stereopatch.core.config import ConfigError as CE
    from stereopatch.core.validation import DataError

    with pytest.raises(CE) as ei:
        FusionConfig(heads=0)
    assert isinstance(ei.value, DataError) and ei.value.kind == "invalid" and ei.value.field == "heads"


def test_from_dict_names_the_path_of_the_bad_field():
    def bad(edit):
        d = to_dict(get_preset("compact"))
        edit(d)
        with pytest.raises(ValueError) as ei:
            from_dict(PolicyConfig, d)
        return str(ei.value)

    assert bad(lambda d: d["act"].update(d_model="128")) == \
        "PolicyConfig.act.d_model: expected an integer, got '128' (a string)"
    assert bad(lambda d: d["perception"].update(rgb="x")) == "PolicyConfig.perception.rgb: expected an object, got 'x' (a string)"
    assert bad(lambda d: d["perception"]["fusion"].update(dropout=float("nan"))) == \
        "PolicyConfig.perception.fusion.dropout: must be finite, got nan"
    assert bad(lambda d: d["perception"].update(grid=[10, True])) == \
        "PolicyConfig.perception.grid[1]: expected an integer, got True (a boolean)"
    assert bad(lambda d: d["dp"].update(down_dims=[])) == "PolicyConfig.dp.down_dims: expected at least 1 values, got 0"
    assert "'zscore' is not a known name; known: auto, meanstd, minmax" in bad(lambda d: d.update(normalization="zscore"))
