"""`navdata audit`: annotation-quality figures recomputed from a build's shards (`dataset`), its charts and maps
(`plots`), the self-contained HTML report (`report`) and the human-rating round trip (`ratings`)."""
