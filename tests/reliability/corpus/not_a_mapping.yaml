# the top level is a list
# expect: :1: a mission file must be a mapping
- mission
- states
