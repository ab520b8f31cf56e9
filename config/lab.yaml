# Settings of the lab the queue worker reads (lmee queue run [--lab-config FILE]).
# `lmee queue notify ...` stores settings in the queue itself; those take precedence.
notify:
  email_to: []                    # e.g. [lab@example.org]; empty: no email
  email_from: lmee@localhost
  smtp_host: localhost
  smtp_port: 25
  smtp_starttls: false
  smtp_user: null
  smtp_password_env: null         # the NAME of an environment variable holding the password
  webhook: null                   # a URL: a JSON POST per message (a chat integration)
  command: null                   # a local command; the facts in LMEE_* environment variables
  suspended_after_s: 300          # a run suspended longer than this also sends a message
