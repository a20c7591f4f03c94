"""The counterfactual action grammar (the recorded files are tested in test_rollout.py)."""

import numpy as np
import pytest

from worldmodel.rerun import whatif


def test_action_spec_grammar():
    recorded = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])
    np.testing.assert_array_equal(whatif.parse_actions("recorded", recorded, 2, 4), recorded[[2, 3, 3, 3]])
    np.testing.assert_array_equal(whatif.parse_actions("hold", recorded, 1, 2), [[2, 20], [2, 20]])
    np.testing.assert_array_equal(whatif.parse_actions("const:7", recorded, 0, 2), [[7, 7], [7, 7]])
    np.testing.assert_array_equal(whatif.parse_actions("const:7,8", recorded, 0, 1), [[7, 8]])
    np.testing.assert_array_equal(whatif.parse_actions("step:+5@1", recorded, 0, 3), [[1, 10], [6, 15], [6, 15]])
    np.testing.assert_array_equal(whatif.parse_actions("offset:-1,1", recorded, 0, 2), [[0, 11], [1, 21]])
    np.testing.assert_array_equal(whatif.parse_actions("ramp:0.5", recorded, 3, 2), [[4.5, 40.5], [5, 41]])
    for bad in ("hold:3", "const", "const:x", "const:1,2,3", "offset:1@2", "jump:1", "const:nan"):
        with pytest.raises(ValueError, match="bad action spec"):
            whatif.parse_actions(bad, recorded, 0, 2)
