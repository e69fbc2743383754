"""The runtime type checker the tests apply to jaxflow and calibrate (conftest.py): beartype,
taking an int where a float is annotated (PEP 484's numeric tower), and through jaxtyping
the array shapes and dtypes of the annotations."""

from beartype import BeartypeConf, beartype

typecheck = beartype(conf=BeartypeConf(is_pep484_tower=True))
