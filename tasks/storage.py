"""S3 credentials kept in Prefect: a Secret block that every flow-run process reads for itself.

``CABI_S3_CREDENTIALS_BLOCK=NAME`` names a Prefect ``Secret`` block whose value is a JSON object
``{"aws_access_key_id": …, "aws_secret_access_key": …}`` (optionally ``aws_session_token`` and
``endpoint_url``). Workers then need only the block's name and the Prefect server, not the keys:
the block is read when an ``s3://`` root is first reached and ``AWS_ACCESS_KEY_ID`` is unset.

    prefect block create secret   # or, in Python:
    Secret(value={"aws_access_key_id": "…", "aws_secret_access_key": "…"}).save("cabi-s3")

Importing this module registers the provider with :mod:`cabi_core.storage.objectstore`, which
knows nothing of Prefect; ``tasks.cache`` (imported by every stage task and flow) imports it.
"""

from __future__ import annotations

import json
import os
from typing import Any, cast

from cabi_core.storage.objectstore import Credentials, RootError, register_credentials

BLOCK_VARIABLE = "CABI_S3_CREDENTIALS_BLOCK"


def block_credentials() -> Credentials | None:
    """The credentials in the Secret block ``$CABI_S3_CREDENTIALS_BLOCK``; None when unset. A
    block that is missing or holds something else is a :class:`RootError` naming it."""
    name = os.environ.get(BLOCK_VARIABLE)
    if not name:
        return None
    # why: prefect's blocks only when a block is named; a local root never loads them
    from prefect.blocks.system import Secret

    try:
        value: Any = cast(Secret, Secret.load(name)).get()  # sync here: Prefect's async_dispatch
    except Exception as err:  # not found, server unreachable
        raise RootError(f"{BLOCK_VARIABLE}={name}: the Secret block cannot be read ({type(err).__name__})") from None
    try:
        return Credentials.model_validate(json.loads(value) if isinstance(value, str) else value)
    except ValueError:  # not JSON, or not the keys (a ValidationError is a ValueError)
        raise RootError(
            f"{BLOCK_VARIABLE}={name}: the block's value must be a JSON object with "
            "aws_access_key_id and aws_secret_access_key"
        ) from None


register_credentials(block_credentials)
