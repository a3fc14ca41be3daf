"""Motion capture: import (AMC, exp-map, DeepMimic), the clip store, windowed datasets."""
from lsp_core.mocap.amc import ClipImportError
from lsp_core.mocap.store import ClipStore, MissingLatentsError, StoreError

__all__ = ["ClipStore", "ClipImportError", "MissingLatentsError", "StoreError"]
