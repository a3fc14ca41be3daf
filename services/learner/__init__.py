"""The learner service (service) and its algorithm plug-ins: V-MPO (in lsp_core) and SAC (sac)."""
