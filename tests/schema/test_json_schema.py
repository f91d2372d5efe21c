"""`amber-hil config schema` is a valid Draft 2020-12 JSON Schema that the shipped robot files satisfy."""

import json
import tomllib
from pathlib import Path

import jsonschema
import pytest

from amber_hil.cli import main
from amber_hil.robot.description import DEFAULT_ROBOT_FILE

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "robot.toml"


@pytest.fixture(scope="module")
def schema():
    from amber_hil.config import robot_file_json_schema

    return robot_file_json_schema()


def test_the_printed_schema_is_valid_draft_2020_12(capsys):
    assert main(["config", "schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(printed)
    limits = printed["$defs"]["Limits"]["properties"]["torque_nm"]
    assert limits["exclusiveMinimum"] == 0 and limits["maximum"] == 1000 and "N*m" in limits["description"]


@pytest.mark.parametrize("path", [DEFAULT_ROBOT_FILE, DEPLOY], ids=["amber3.toml", "deploy-robot.toml"])
def test_the_shipped_robot_files_validate(schema, path):
    doc = tomllib.loads(path.read_text())
    jsonschema.Draft202012Validator(schema).validate(doc)


@pytest.mark.parametrize(
    "text, where",
    [
        ("[limits]\ntorque_nm = 1e9\n", ["limits", "torque_nm"]),
        ("[gait]\nstep_length = 5.0\n", ["gait", "step_length"]),
        (
            "[[drives]]\njoint = 'left_hip'\nchannel = 'can0'\nnode_id = 1\nkp = 1.0\nkd = 0.0\ndirecton = -1\n",
            ["drives", 0],
        ),
        ("[limts]\ntorque_nm = 20.0\n", []),
    ],
)
def test_a_bad_file_does_not(schema, text, where):
    errors = list(jsonschema.Draft202012Validator(schema).iter_errors(tomllib.loads(text)))
    assert errors and list(errors[0].absolute_path) == where


def test_every_field_has_a_description(schema):
    missing = [
        f"{name}.{key}"
        for name, d in schema["$defs"].items()
        for key, p in d.get("properties", {}).items()
        if not p.get("description")
    ]
    assert missing == []
