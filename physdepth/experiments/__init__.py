"""The paper's experiments as code: the ablation rows and the report of the deciding run."""
