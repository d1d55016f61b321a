"""``topofold data perception``, ``topofold train perception``, ``topofold eval perception``
(hooks for topofold.modelcli; filled in by the perception issue)."""
