"""Runtime helpers shared by every floor above the core (one implementation each):

  files.py    atomic writes (temp name in the same folder, fsync, ``os.replace``) of bytes, text, JSON, and any
              file a library writes itself (``atomic_path``)
  storage.py  local paths and fsspec URLs: resolve, join, stage a local folder to a URL, fetch a URL to a folder
  cluster.py  the one policy for connecting to Ray, and the KubeRay worker-pool resources
  memory.py   this process's resident memory and its peak (resettable), for memory benchmarks and tests

Nothing here imports Ray at module level; ``cluster`` imports it inside its functions.
"""
