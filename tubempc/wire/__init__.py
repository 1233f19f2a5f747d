"""What crosses a process boundary: every wire message and its codec (:mod:`.messages`), every
Zenoh key expression (:mod:`.keys`), and the MCAP recording of them (:mod:`.recording`). Plain
bytes and files: nothing here imports Zenoh (see ``docs/wire.md``)."""
