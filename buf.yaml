# buf configuration for the rndf wire contract (https://buf.build/docs/configuration/v2/buf-yaml).
# It sits at the repository root, with the module in proto/, so that both
#   buf lint
#   buf breaking --against '.git#branch=main'
# run from the root without a `subdir=` argument; see proto/README.md.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
    # Every service, method, message, field, enum, value and oneof must
    # carry a comment: the .proto files are the API reference.
    - COMMENTS
breaking:
  use:
    # FILE: the strictest set; generated code depends on file-level names.
    - FILE
