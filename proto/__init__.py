"""Generated protocol modules (``python -m fedvru.proto.codegen`` rewrites them).

The sources are ``fedvru/v1/*.proto`` beside this file.
"""
