"""Keep rerun from calling home: its usage analytics are switched off for this process and its children.

rerun 0.41 has no environment variable that opts out of analytics. The opt-out is the
`analytics_enabled` field of `$XDG_CONFIG_HOME/rerun/analytics.json` (what `rerun analytics
disable` writes). The Python SDK wheel is built without the analytics feature, but the native
viewer started by `--mode spawn` (the `rerun` executable) has it; it inherits this process's
environment, so pointing XDG_CONFIG_HOME at a private directory whose analytics.json says
`false` turns it off without touching the user's own configuration. The web viewer that runs in
a browser is kept offline separately (see webproxy).
"""

import atexit
import json
import os
import shutil
import tempfile
from pathlib import Path


def disable_rerun_analytics(env: os._Environ | dict = os.environ) -> Path:
    """Point rerun's config directory (XDG_CONFIG_HOME) at a private one with analytics off; return its analytics.json."""
    root = Path(tempfile.mkdtemp(prefix="imubus-viz-rerun-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    config = root / "rerun" / "analytics.json"
    config.parent.mkdir(parents=True)
    config.write_text(json.dumps({
        "analytics_enabled": False,
        "analytics_id": "",
        "metadata": {},
        "config_file_path": str(config),
        "data_dir_path": str(root / "data"),
    }))
    env["XDG_CONFIG_HOME"] = str(root)
    return config
