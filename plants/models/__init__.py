"""Built-in plant models; every module here is imported by the registry."""
