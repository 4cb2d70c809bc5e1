"""The three BrAPI observation variables of the export (trait, method and scale each):
rind penetration resistance (N), stalk diameter (mm), stalk count (stalks per plot). Their
DbIds are fixed, so every export names them alike."""

from __future__ import annotations

from typing import Any

from server.services.export.brapi import (
    ExternalReference,
    ObservationVariable,
    ValidValues,
    VariableMethod,
    VariableScale,
    VariableTrait,
)

SOURCE = "stalkbot"
"""The ``referenceSource`` of every object's external reference."""
DECIMALS = 2
"""Decimal places of forces (0.01 N) and diameters (0.01 mm): finer than either is measured."""

RESISTANCE = "stalkbot-rind-penetration-resistance"
DIAMETER = "stalkbot-stalk-diameter"
COUNT = "stalkbot-stalk-count"


def refs(db_id: str) -> list[ExternalReference]:
    return [ExternalReference(referenceSource=SOURCE, referenceId=db_id)]


def _variable(
    db_id: str,
    name: str,
    trait: dict[str, Any],
    method: dict[str, Any],
    scale: dict[str, Any],
) -> ObservationVariable:
    return ObservationVariable(
        observationVariableDbId=db_id,
        observationVariableName=name,
        trait=VariableTrait(traitDbId=f"{db_id}-trait", **trait),
        method=VariableMethod(methodDbId=f"{db_id}-method", **method),
        scale=VariableScale(scaleDbId=f"{db_id}-scale", **scale),
        externalReferences=refs(db_id),
    )


THESIS = (
    "M. Jenkins, Detecting and Grasping Sorghum Stalks in Outdoor Occluded Environments, "
    "CMU-RI-TR-17-61, Carnegie Mellon University, 2017"
)

VARIABLES: tuple[ObservationVariable, ...] = (
    _variable(
        RESISTANCE,
        "Rind penetration resistance (N)",
        {
            "traitName": "rind penetration resistance",
            "traitClass": "agronomical",
            "traitDescription": "Peak force needed to push a needle through the stalk's rind, "
            "a measure of stalk strength and lodging resistance",
            "entity": "stalk rind",
            "attribute": "penetration resistance",
            "mainAbbreviation": "RPR",
        },
        {
            "methodName": "rind penetrometer, peak force",
            "methodClass": "Measurement",
            "description": "The stalk is gripped in a v-block and a needle driven through its "
            "rind; the value is the peak force before the puncture. Automated readings come "
            "from stalkbot's arm (its load cell), manual ones from a hand penetrometer "
            "(additionalInfo.source says which).",
            "bibliographicalReference": THESIS,
        },
        {
            "scaleName": "newton",
            "dataType": "Numerical",
            "units": "N",
            "decimalPlaces": DECIMALS,
            # the bounds the store accepts a reading's force within (server/api/schemas.py)
            "validValues": ValidValues(min=0, max=2000, minimumValue="0", maximumValue="2000"),
        },
    ),
    _variable(
        DIAMETER,
        "Stalk diameter (mm)",
        {
            "traitName": "stalk diameter",
            "traitClass": "morphological",
            "traitDescription": "Diameter of the stalk where the penetrometer reading is taken",
            "entity": "stalk",
            "attribute": "diameter",
            "mainAbbreviation": "SD",
        },
        {
            "methodName": "gripper gap at the penetrometer reading",
            "methodClass": "Measurement",
            "description": "Automated: the gap of the gripper's fingers (plunger encoder) when "
            "the v-block closes on the stalk; manual: calipers at the reading's height.",
            "bibliographicalReference": THESIS,
        },
        {
            "scaleName": "millimetre",
            "dataType": "Numerical",
            "units": "mm",
            "decimalPlaces": DECIMALS,
            "validValues": ValidValues(min=0, max=200, minimumValue="0", maximumValue="200"),
        },
    ),
    _variable(
        COUNT,
        "Stalk count (stalks per plot)",
        {
            "traitName": "stalk count",
            "traitClass": "agronomical",
            "traitDescription": "Number of stalks standing in a plot",
            "entity": "plot",
            "attribute": "stalk count",
        },
        {
            "methodName": "accepted stalk labels",
            "methodClass": "Counting",
            "description": "Stalks marked in the plot's point clouds (by a labeller, or "
            "detected and accepted by one), counted; rejected and proposed labels are not.",
        },
        {
            "scaleName": "count",
            "dataType": "Numerical",
            "units": "stalks",
            "decimalPlaces": 0,
            "validValues": ValidValues(min=0, minimumValue="0"),
        },
    ),
)
NAMES = {v.observationVariableDbId: v.observationVariableName for v in VARIABLES}
"""Each variable's name by its DbId."""
