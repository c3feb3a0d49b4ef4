"""The model contract parses what it serialises and rejects malformed metadata by name."""

import json

import pytest

from surfacenet_cli.contract import default_contract, parse_contract
from surfacenet_cli.conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS
from surfacenet_cli.errors import ModelError


def test_channel_layout_is_contiguous_in_map_order():
    stops = [CHANNEL_SLICES[m].stop - CHANNEL_SLICES[m].start for m in MAP_NAMES]
    assert stops == [3, 3, 1, 3]
    assert TOTAL_CHANNELS == 10


def test_round_trip():
    contract = default_contract(name="x", version="1", extras={"metrics": {"rmse": 0.1}})
    parsed = parse_contract(contract.to_json())
    assert parsed == contract
    assert parsed.output_channels == 10


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("input"), "malformed"),
        (lambda d: d["output"]["maps"].pop("normal"), "lacks map"),
        (lambda d: d["output"]["maps"]["roughness"].update(channels=[6, 8]), "span 1"),
        (lambda d: d["input"].update(encoding="xyz"), "encoding"),
        (lambda d: d.update(schema=99), "schema"),
        (lambda d: d["output"]["maps"].update(albedo={"channels": [0, 3]}), "unknown"),
    ],
)
def test_rejects(mutate, message):
    doc = json.loads(default_contract().to_json())
    mutate(doc)
    with pytest.raises(ModelError, match=message):
        parse_contract(json.dumps(doc))


def test_missing_and_invalid_json():
    with pytest.raises(ModelError, match="no 'surfacenet' metadata"):
        parse_contract(None)
    with pytest.raises(ModelError, match="not valid JSON"):
        parse_contract("{")


def test_light_channels_round_trip_and_are_checked():
    contract = default_contract(light="flash-offset")
    assert (contract.input.channels, contract.input.light_channels) == (6, 3)
    doc = json.loads(contract.to_json())
    assert doc["input"]["light"] == "flash-offset" and doc["input"]["channels"] == 6
    assert parse_contract(contract.to_json()) == contract
    assert "light" not in json.loads(default_contract().to_json())["input"]
    for change, message in (({"light": "sky-map"}, "light encoding 'sky-map' is unknown"),
                            ({"channels": 5}, "must have 6 channels, got 5"),
                            ({"light": None, "channels": 6}, "input must have 3 channels, got 6")):
        bad = json.loads(contract.to_json())
        bad["input"].update(change)
        with pytest.raises(ModelError, match=message):
            parse_contract(json.dumps(bad))
