# Temporary re-export while the move to excavrl.runtime lands; removed in the same change.
from ..runtime.provenance import *  # noqa: F401,F403
from ..runtime.provenance import versions, write_json_atomic  # noqa: F401
