# pre-commit hooks evagate offers other repositories: `evagate suite validate` on every changed suite
# (schema, start-state files, environments; no JAX, under a second per suite).
- id: evagate-suite-validate
  name: evagate suite validate
  description: Check evagate assessment suites (schema, start states, environments).
  entry: evagate suite validate
  language: python
  files: ^suites/.*\.ya?ml$
  pass_filenames: true
