"""The public drive API: what a hardware integrator imports to put an arm behind ctm.

    from ctm.drive import Drive, Reading

Subclass `Drive` and register the class (an entry point in the `ctm.drives` group, or
`--drive module:Class`); docs/drives.md walks through it. Everything here is stable across
ctm's internal layout: import drives' names from this module only.
"""

from ctm.common.drive import Drive, DriveFault, GroundTruth, Reading
from ctm.common.scenario import Scenario

__all__ = ["Drive", "DriveFault", "GroundTruth", "Reading", "Scenario"]
