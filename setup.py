"""Package layout for setuptools (everything else is in pyproject.toml).

The repository keeps its Hydra config tree at the top level (``configs/``); a wheel or a non-editable install
carries it as the package data ``ekalibr_torch/configs`` so the app finds it without a checkout
(``ekalibr_torch.pipeline.config_tree.config_dir`` looks in both places).
"""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["ekalibr_torch", "ekalibr_torch.*"]) + ["ekalibr_torch.configs"],
    package_dir={"ekalibr_torch.configs": "configs"},
    package_data={"ekalibr_torch": ["py.typed"], "ekalibr_torch.configs": ["*.yaml", "*/*.yaml", "*/*/*.yaml"]},
)
